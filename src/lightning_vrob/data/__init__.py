"""Datasets and data modules: LIBERO/robomimic HDF5 and LeRobot demos as batch-contract dicts.

- :class:`MultiViewChunkDataset`: one item per timestep (two upright views, instruction, normalised action
  chunk, proprio) over HDF5 files and LeRobot v3.0/v2.x datasets.
- :mod:`~lightning_vrob.data.sources`: episode sources (:class:`HDF5Source`, :class:`LeRobotSource`, ``open_sources``);
  its public names (``sources.__all__``) are re-exported here.
- :class:`MultiViewDataModule`: episode-level train/val split, loaders, statistics in checkpoints.
- :func:`random_shift`: the per-view random-shift augmentation (``MultiViewDataModule(random_shift=4)``).
- :class:`ResumableShuffleSampler`: training order from ``(seed, epoch)``, exact mid-epoch resume.
- :class:`ActionStats`: normalisation statistics (``bounds_q99``, ``bounds``, ``mean_std``, ``none``).
- :mod:`~lightning_vrob.data.synthetic`: writers of small, structurally real LIBERO HDF5 / LeRobot datasets.
"""

from typing import Any

from lightning_vrob.data import sources
from lightning_vrob.data.augment import random_shift
from lightning_vrob.data.datamodule import MultiViewDataModule, NotSetUpError, collate_batch, split_episodes
from lightning_vrob.data.dataset import MultiViewChunkDataset
from lightning_vrob.data.sampling import ResumableDataLoader, ResumableShuffleSampler
from lightning_vrob.data.sources import *  # noqa: F403 -- the episode sources' public names, listed once, in sources
from lightning_vrob.data.stats import NORM_MODES, ActionStats, NormMode

_SYNTHETIC = (
    "index_colour",
    "task_instruction",
    "write_synthetic_lerobot_v3",
    "write_synthetic_libero_hdf5",
    "write_synthetic_libero_suite",
)


def __getattr__(name: str) -> Any:
    # the synthetic writers load lazily, so `python -m lightning_vrob.data.synthetic` runs cleanly
    if name in _SYNTHETIC:
        from lightning_vrob.data import synthetic

        return getattr(synthetic, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "NORM_MODES",
    "ActionStats",
    "MultiViewChunkDataset",
    "MultiViewDataModule",
    "NormMode",
    "NotSetUpError",
    "ResumableDataLoader",
    "ResumableShuffleSampler",
    "collate_batch",
    "random_shift",
    "split_episodes",
    *_SYNTHETIC,
]
__all__ += sources.__all__
