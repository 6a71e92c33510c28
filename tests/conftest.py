"""Shared test set-up: offline hub, one thread per test process, headless rendering."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402

# One intra-op thread: on 2 shared cores (simulator workers, DataLoader workers) more threads were measured
# to slow torch 3-8x (measured on 2-core machines); one thread also keeps timings and float reductions repeatable.
torch.set_num_threads(1)


def make_batch(b: int = 4, size: int = 32, t: int = 8, a: int = 7, p: int = 8, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "views": {
            "third": torch.rand(b, 3, size, size, generator=g),
            "wrist": torch.rand(b, 3, size, size, generator=g),
        },
        "instruction": [f"pick up object {i}" for i in range(b)],
        "actions": torch.rand(b, t, a, generator=g) * 2 - 1,
        "proprio": torch.rand(b, p, generator=g),
    }


@pytest.fixture
def batch() -> dict:
    return make_batch()


@pytest.fixture
def quiet_lightning():
    """The test runs with :func:`_toy.ignore_lightning_noise`'s filters (restored after)."""
    import warnings

    from _toy import ignore_lightning_noise

    with warnings.catch_warnings():
        ignore_lightning_noise()
        yield
