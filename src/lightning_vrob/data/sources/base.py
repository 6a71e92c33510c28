"""What every episode source provides: episode metadata, in-memory actions/proprio, lazily read raw frames.

An :class:`EpisodeSource` is one file or dataset directory (:class:`~lightning_vrob.data.sources.hdf5.HDF5Source`,
:class:`~lightning_vrob.data.sources.lerobot.LeRobotSource`); :class:`~lightning_vrob.data.MultiViewChunkDataset`
indexes the timesteps of one or more sources. This module imports no other module of the data package.
"""

from __future__ import annotations

import abc
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from lightning_vrob.batch import VIEW_NAMES


class DataFormatError(ValueError):
    """A dataset file does not have the expected layout; the message names the file and the problem."""


class MissingKeyError(DataFormatError, KeyError):
    """A required key is missing; the message names the key, the file and the keys that exist."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class EpisodeInfo:
    """Description of one episode.

    Attributes:
        key: the episode's name in its source (``"demo_3"``, ``"episode_000012"``).
        length: number of timesteps.
        instruction: the language instruction.
        task: the stratification group "task" (the file for HDF5, the task string for LeRobot).
        suite: the stratification group "suite" (the parent directory for HDF5, the dataset root for LeRobot).
        path: the file or directory it comes from.
        init_state: the benchmark init state the episode started from (the generator's ``init_state_index``
            demo attribute), or None when the data does not say (LIBERO's own files, LeRobot ports).
        benchmark_suite: the benchmark suite of the task (``"libero_spatial"``; the generator's file attribute
            ``lightning_vrob_generator``), or None when unknown.
        benchmark_task_id: the task's index in that suite, or None when unknown.
        render_detail: the mesh detail its frames were rendered at (``"full"`` or ``"faces<=N"``, see
            :class:`lightning_vrob.sim.envs.SimEnv`): what the generator recorded, else ``"full"`` (LIBERO's own
            files and LeRobot ports are rendered with the meshes as authored).
    """

    key: str
    length: int
    instruction: str
    task: str
    suite: str
    path: str
    init_state: int | None = None
    benchmark_suite: str | None = None
    benchmark_task_id: int | None = None
    render_detail: str = "full"

    @property
    def start(self) -> tuple[str, int, int] | None:
        """``(benchmark_suite, benchmark_task_id, init_state)``, or None when any of them is unknown."""
        if self.benchmark_suite is None or self.benchmark_task_id is None or self.init_state is None:
            return None
        return (self.benchmark_suite, self.benchmark_task_id, self.init_state)


def check_view_keys(view_keys: Mapping[str, Any] | None, name: str = "view_keys") -> dict[str, Any] | None:
    """``view_keys`` as ``{"third": ..., "wrist": ...}`` in view order (None passes through).

    Raises:
        ValueError: not a mapping with exactly the two view names (names ``name`` and what it got).
    """
    if view_keys is None:
        return None
    if not isinstance(view_keys, Mapping) or set(view_keys) != set(VIEW_NAMES):
        got = sorted(view_keys) if isinstance(view_keys, Mapping) else type(view_keys).__name__
        raise ValueError(f"{name}: expected a dict with exactly the keys {list(VIEW_NAMES)}, got {got}")
    return {v: view_keys[v] for v in VIEW_NAMES}


class EpisodeSource(abc.ABC):
    """A set of episodes: metadata, in-memory actions/proprio, and lazily read raw frames.

    Subclasses fill ``episodes``, ``_actions`` and ``_proprio`` in ``__init__`` and implement
    :meth:`read_frame`. Open file handles must be created lazily per process (see :meth:`_check_pid`) and
    dropped by ``__getstate__`` so a source pickles into spawned DataLoader workers.
    """

    kind: str = "source"
    default_flip: bool = False
    """Whether raw frames are stored upside down (LIBERO renders 180° rotated)."""

    def __init__(self) -> None:
        self.episodes: list[EpisodeInfo] = []
        self._actions: list[np.ndarray] = []
        self._proprio: list[np.ndarray | None] = []
        self.image_shapes: dict[str, tuple[int, int]] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.episodes)

    def actions(self, ep: int) -> np.ndarray:
        """Raw actions (L, A) float32 of episode ``ep`` (index into :attr:`episodes`)."""
        return self._actions[ep]

    def proprio(self, ep: int) -> np.ndarray | None:
        """Raw proprio (L, P) float32 of episode ``ep``, or None when not loaded."""
        return self._proprio[ep]

    @abc.abstractmethod
    def read_frame(self, ep: int, t: int) -> dict[str, np.ndarray]:
        """Raw frames at timestep ``t``: ``{"third": (H,W,3) uint8, "wrist": (H,W,3) uint8}`` as stored."""

    def read_episode(self, ep: int) -> dict[str, np.ndarray]:
        """All raw frames of an episode: ``{view: (L,H,W,3) uint8}`` (used by ``cache_in_memory``)."""
        frames = [self.read_frame(ep, t) for t in range(self.episodes[ep].length)]
        return {v: np.stack([f[v] for f in frames]) for v in VIEW_NAMES}

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op for sources without handles
        """Close open handles of this process."""

    def _fresh_handles(self) -> dict[str, Any]:
        """Attribute name -> empty value of every per-process handle attribute (override when holding any)."""
        return {}

    def _check_pid(self) -> None:
        """Forget handles inherited from a parent process (after fork) without using them."""
        if self._pid != os.getpid():
            self.__dict__.update(self._fresh_handles())
            self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(self._fresh_handles())
        return state
