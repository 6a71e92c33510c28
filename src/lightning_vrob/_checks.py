"""Argument predicates: is this value an int / a finite real number, optionally within bounds?

This module owns the one definition of "an int" and "a real number" that the argument checks of the package use:
a ``bool`` is never a number here (``True`` would otherwise pass as ``1``), numpy scalars are accepted where a call
site asks for them (``numpy=True``), and a real number must be finite. The predicates only answer yes or no; the
``ValueError`` messages stay at the call sites, because they name the argument and its contract.

Bounds are inclusive unless a site says otherwise, matching the message that the site writes: ``is_int(x, 0, n - 1)``
for ``[0, n)``, ``is_real(x, 0, 1, lo_open=True)`` for ``(0, 1]``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["is_int", "is_real"]


def is_int(x: object, lo: int | None = None, hi: int | None = None, *, numpy: bool = False) -> bool:
    """Whether ``x`` is an int, not a bool, with ``lo <= x <= hi`` (a ``None`` bound is not checked).

    Args:
        x: the value to check.
        lo: inclusive lower bound, or None.
        hi: inclusive upper bound, or None.
        numpy: also accept numpy integers (``np.int64`` ...); by default only Python ints, for arguments that are
            stored or serialized as given.

    Examples:
        >>> is_int(3, 1), is_int(0, 1), is_int(True), is_int(2.0)
        (True, False, False, False)
        >>> is_int(np.int64(4), 0, 4), is_int(np.int64(4), numpy=True), is_int(np.int64(4), 0, 4, numpy=True)
        (False, True, True)
    """
    if isinstance(x, bool) or not isinstance(x, (int, np.integer) if numpy else int):
        return False
    v = int(x)
    return (lo is None or v >= lo) and (hi is None or v <= hi)


def is_real(
    x: object,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    numpy: bool = False,
) -> bool:
    """Whether ``x`` is a finite real number, not a bool, within the bounds (a ``None`` bound is not checked).

    Without ``numpy`` the accepted types are ``int`` and ``float`` (``np.float64`` is a ``float`` subclass, so it
    passes; ``np.float32`` and numpy integers do not). NaN, +-inf, and ints too large for a float are refused.

    Args:
        x: the value to check.
        lo: lower bound, or None; inclusive unless ``lo_open``.
        hi: upper bound, or None; inclusive unless ``hi_open``.
        lo_open: the lower bound is exclusive (``lo < x``).
        hi_open: the upper bound is exclusive (``x < hi``).
        numpy: also accept numpy integer and floating scalars.

    Examples:
        >>> is_real(0.5, 0, 1), is_real(0, 0, 1, lo_open=True), is_real(1, 0, 1, hi_open=True)
        (True, False, False)
        >>> is_real(float("nan")), is_real(float("inf")), is_real(False), is_real("1")
        (False, False, False, False)
        >>> is_real(np.float32(0.5), 0, 1), is_real(np.float32(0.5), 0, 1, numpy=True)
        (False, True)
    """
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating) if numpy else (int, float)):
        return False
    try:
        if not math.isfinite(x):
            return False
    except OverflowError:  # an int beyond the float range
        return False
    if lo is not None and (x <= lo if lo_open else x < lo):
        return False
    return hi is None or bool(x < hi if hi_open else x <= hi)  # bool, not np.bool_, for numpy scalars
