"""LIBERO-Plus's noise kinds as the library applies them (agreement with upstream's pixels: test_liberoplus_upstream)."""

from __future__ import annotations

import numpy as np
import pytest

from lightning_vrob.sim.liberoplus_noise import NOISE_KINDS, liberoplus_noise, noise_kind


def _frame(size: int = 32) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    img = np.stack([xx * 255 // size, yy * 255 // size, (xx + yy) * 127 // size], -1)
    return img.astype(np.uint8)


def test_levels_map_to_kinds_and_severities() -> None:
    assert [noise_kind(n) for n in (1, 10, 11, 20, 21, 31, 41, 50)] == [
        ("motion_blur", 1), ("motion_blur", 10), ("gaussian_blur", 1), ("gaussian_blur", 10), ("zoom_blur", 1),
        ("fog", 1), ("glass_blur", 1), ("glass_blur", 10),
    ]  # fmt: skip
    for bad in (0, 51, 2.5, "3", None):
        with pytest.raises(ValueError, match="level: expected a LIBERO-Plus noise level"):
            noise_kind(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("level", [1, 15, 25, 35, 41])
def test_each_kind_is_seeded_changes_the_frame_and_keeps_its_format(level: int) -> None:
    img = _frame()
    a = liberoplus_noise(img, level, np.random.RandomState(3))
    b = liberoplus_noise(img, level, np.random.RandomState(3))
    assert a.shape == img.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)  # the same generator state gives the same pixels
    assert np.abs(a.astype(int) - img).mean() > 0.5
    if noise_kind(level)[0] in ("motion_blur", "fog", "glass_blur"):  # the random kinds depend on the draws
        c = liberoplus_noise(img, level, np.random.RandomState(4))
        assert not np.array_equal(a, c)


def test_upright_frames_are_corrupted_as_robosuite_renders_them() -> None:
    img = _frame()
    raw = liberoplus_noise(img[::-1, ::-1], 5, np.random.RandomState(0))
    up = liberoplus_noise(img, 5, np.random.RandomState(0), upright=True)
    np.testing.assert_array_equal(up, raw[::-1, ::-1])


def test_bad_inputs_name_the_argument() -> None:
    with pytest.raises(ValueError, match=r"image: expected an \(H, W, 3\) uint8"):
        liberoplus_noise(np.zeros((8, 8, 3), np.float32), 1, np.random.RandomState(0))
    with pytest.raises(ValueError, match="zoom blur expects a square"):
        liberoplus_noise(np.zeros((8, 12, 3), np.uint8), 25, np.random.RandomState(0))
    with pytest.raises(ValueError, match="rng: expected a numpy.random.RandomState"):
        liberoplus_noise(_frame(), 1, np.random.default_rng(0))  # type: ignore[arg-type]
    assert len(NOISE_KINDS) == 5
