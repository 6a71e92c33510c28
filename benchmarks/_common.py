"""Helpers shared by the benchmark scripts: timing with medians and batch construction."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 2) -> tuple[float, list[float]]:
    """Median wall time of ``fn`` in seconds over ``repeats`` calls after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def random_batch(b: int, size: int, chunk: int = 8, action_dim: int = 7, proprio: int = 8, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "views": {v: torch.rand(b, 3, size, size, generator=g) for v in ("third", "wrist")},
        "instruction": [f"put the object {i} in the basket" for i in range(b)],
        "actions": torch.rand(b, chunk, action_dim, generator=g) * 2 - 1,
        "proprio": torch.rand(b, proprio, generator=g),
    }
