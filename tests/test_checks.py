"""Tests of the argument predicates in lightning_vrob._checks."""

from __future__ import annotations

import enum
import math

import numpy as np
import pytest

from lightning_vrob._checks import is_int, is_real
from lightning_vrob.callbacks._schedule import validate_int, validate_prob


class _Level(enum.IntEnum):
    LOW = 1


@pytest.mark.parametrize("x", [True, False, np.True_, 1.0, 2.5, "1", None, [1], math.nan])
def test_is_int_refuses_bools_and_non_ints(x: object) -> None:
    assert not is_int(x)
    assert not is_int(x, numpy=True)


@pytest.mark.parametrize("x", [0, -3, 10**30, _Level.LOW])
def test_is_int_accepts_python_ints(x: int) -> None:
    assert is_int(x)
    assert is_int(x, numpy=True)


@pytest.mark.parametrize("x", [np.int8(3), np.int64(3), np.uint16(3), np.intp(3)])
def test_is_int_accepts_numpy_ints_only_when_asked(x: np.integer) -> None:
    assert not is_int(x)
    assert is_int(x, numpy=True)
    assert is_int(x, 3, 3, numpy=True)
    assert not is_int(x, 4, numpy=True) and not is_int(x, hi=2, numpy=True)


def test_is_int_bounds_are_inclusive() -> None:
    assert is_int(1, 1) and not is_int(0, 1)
    assert is_int(5, 1, 5) and is_int(1, 1, 5) and not is_int(6, 1, 5) and not is_int(0, 1, 5)
    assert is_int(-(10**40), hi=0) and not is_int(1, hi=0)
    assert not is_int(0, 0, -1)  # an empty range accepts nothing
    assert is_int(np.uint64(2**64 - 1), 0, numpy=True) and not is_int(np.int64(-1), 0, numpy=True)


@pytest.mark.parametrize("x", [True, False, np.True_, "0.5", None, 1j, [0.5]])
def test_is_real_refuses_bools_and_non_numbers(x: object) -> None:
    assert not is_real(x)
    assert not is_real(x, numpy=True)


@pytest.mark.parametrize("x", [math.nan, math.inf, -math.inf, np.float64("nan"), np.float32("inf"), 10**400])
def test_is_real_refuses_non_finite_values(x: object) -> None:
    assert not is_real(x)
    assert not is_real(x, numpy=True)


def test_is_real_accepts_ints_floats_and_float64() -> None:
    for x in (0, -2, 0.5, 1e300, np.float64(0.25)):
        assert is_real(x) and is_real(x, numpy=True)


@pytest.mark.parametrize("x", [np.float32(0.5), np.float16(0.5), np.int64(0), np.uint8(1)])
def test_is_real_accepts_other_numpy_scalars_only_when_asked(x: object) -> None:
    assert not is_real(x)
    assert is_real(x, numpy=True)
    assert is_real(x, 0, 1, numpy=True)
    assert type(is_real(x, 0, 1, numpy=True)) is bool and type(is_int(np.int64(1), 0, 1, numpy=True)) is bool


def test_is_real_bounds_inclusive_by_default() -> None:
    assert is_real(0, 0, 1) and is_real(1, 0, 1) and is_real(0.0, 0.0)
    assert not is_real(-1e-12, 0, 1) and not is_real(1 + 1e-12, 0, 1)
    assert is_real(-5, hi=0) and not is_real(0.1, hi=0)


def test_is_real_open_bounds() -> None:
    assert not is_real(0, 0, 1, lo_open=True) and is_real(1, 0, 1, lo_open=True) and is_real(1e-300, 0, lo_open=True)
    assert is_real(0, 0, 1, hi_open=True) and not is_real(1, 0, 1, hi_open=True) and is_real(0.999, 0, 1, hi_open=True)
    assert not is_real(0, 0, 1, lo_open=True, hi_open=True) and not is_real(1, 0, 1, lo_open=True, hi_open=True)
    assert not is_real(0.5, 0.5, 0.5, lo_open=True) and is_real(0.5, 0.5, 0.5)


def test_schedule_validators_use_the_predicates() -> None:
    assert validate_int("n", 3, minimum=1) == 3 and validate_prob("p", 1) == 1.0
    with pytest.raises(ValueError, match=r"^n: expected an int >= 1, got True$"):
        validate_int("n", True, minimum=1)
    with pytest.raises(ValueError, match=r"^n: expected an int, got 1.0$"):
        validate_int("n", 1.0)
    for bad in (True, math.nan, -0.1, 1.5, 10**400):
        with pytest.raises(ValueError, match=r"^p: expected a number in \[0, 1\], got "):
            validate_prob("p", bad)
