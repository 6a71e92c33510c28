"""The substitution intervention's frames: a fixed, seeded bank of demos, one substitute episode per evaluated one.

``swap_<view>`` replaces the view at every policy call by the same camera's frame of *another task's* demo at the
matching time step (the frame before the demo's action ``t`` when the evaluated episode has executed ``t`` control
steps; the demo's last frame after it ended). It is a removal that stays in the training distribution: the frame is
a real frame of that camera, only of the wrong scene, which is what View Swap trains a policy to ignore, unlike a
black or a mean-gray frame the policy never saw.

Paired across runs and checkpoints: the bank is chosen from the training data with a seed (``per_task`` demos of
every task, by sorted episode name), and an evaluated episode's substitute is a function of the seed and the
episode (suite, task, init state, start, variant) only, the same for ``swap_third`` and ``swap_wrist``. Two runs
trained on the same demos evaluate against the same substitutes; :attr:`SubstitutionBank.fingerprint` says which.
"""

from __future__ import annotations

import functools
import hashlib
import json
import random
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob.conditions import VIEW_NAMES

__all__ = ["BankEpisode", "SubstitutionBank"]

_KEEP_LOADED = 8
"""Lazily read demos kept in memory (a run holds one substitute demo per busy worker)."""


def _check_frames(ep: Any, frames: Mapping[str, np.ndarray]) -> None:
    shapes = {v: getattr(frames.get(v), "shape", None) for v in VIEW_NAMES}
    ok = all(s is not None and len(s) == 4 and s[-1] == 3 for s in shapes.values())
    if not ok or {s[0] for s in shapes.values() if s} != {ep.length} or ep.length < 1:
        raise ValueError(
            f"episodes: {ep.name!r} needs frames of both views {list(VIEW_NAMES)} as (L, H, W, 3) arrays of one "
            f"length L = {ep.length} >= 1, got shapes {shapes}"
        )


@dataclass(frozen=True)
class BankEpisode:
    """One demo of the bank: its task, name and upright frames ``{view: (L, H, W, 3) uint8}``, held or read on use.

    Attributes:
        task: ``(suite, task_id)`` of the benchmark task when the data records it, else ``(task group, -1)``.
        instruction: the demo's instruction (a different instruction is a different task when ids are unknown).
        name: the episode's name in its source (``"<file>/demo_3"``), for the fingerprint and the records.
        frames: ``{"third": (L, H, W, 3), "wrist": (L, H, W, 3)}`` uint8, upright, as stored; or None with ``load``.
        load: reads ``frames`` when first needed (the bank keeps the few in use, not every demo's frames: two demos
            of 40 tasks at 224 px would be ~6 GB).
        length: L; derived from ``frames`` when they are given.
    """

    task: tuple[str, int]
    instruction: str
    name: str
    frames: Mapping[str, np.ndarray] | None = None
    load: Callable[[], Mapping[str, np.ndarray]] | None = None
    length: int = 0

    def __post_init__(self) -> None:
        if self.frames is not None:
            first = getattr(self.frames.get(VIEW_NAMES[0]), "shape", (0,))
            object.__setattr__(self, "length", int(first[0]) if len(first) else 0)
        elif self.load is None:
            raise ValueError(f"frames: BankEpisode {self.name!r} needs its frames or a load() that reads them")


class SubstitutionBank:
    """Demos handing every evaluated episode the frames of another task's demo (see the module docstring).

    Args:
        episodes: the bank's demos (at least two tasks).
        seed: chooses each evaluated episode's substitute.

    Raises:
        ValueError: fewer than two tasks, an episode without both views or with views of unequal lengths.
    """

    def __init__(self, episodes: Sequence[BankEpisode], *, seed: int = 0) -> None:
        if not is_int(seed, 0):
            raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
        eps = sorted(episodes, key=lambda e: (e.task, e.name))
        for e in eps:
            if e.frames is not None:
                _check_frames(e, e.frames)
            elif e.length < 1:
                raise ValueError(f"episodes: {e.name!r} has length {e.length}; expected >= 1")
        if len({e.task for e in eps}) < 2:
            raise ValueError(
                f"episodes: a substitute comes from another task's demo, so the bank needs demos of at least two "
                f"tasks; got {sorted({e.task for e in eps})}"
            )
        self.episodes: list[BankEpisode] = eps
        self.seed = int(seed)
        ident = [(e.task, e.name, e.instruction, e.length) for e in eps] + [("seed", self.seed)]
        self.fingerprint: str = hashlib.sha256(json.dumps(ident).encode()).hexdigest()[:16]
        """Which demos and seed: two banks with one fingerprint hand every episode the same substitute."""
        self._loaded: OrderedDict[str, Mapping[str, np.ndarray]] = OrderedDict()  # the lazily read demos in use

    # ------------------------------------------------------------------------------------------- building
    @classmethod
    def from_dataset(cls, dataset: Any, per_task: int = 2, *, seed: int = 0) -> SubstitutionBank:
        """``per_task`` demos of every task of a :class:`~lightning_vrob.data.MultiViewChunkDataset` (e.g. the
        training set), drawn with ``seed`` from its episodes sorted by name.

        A task is the episode's benchmark ``(suite, task_id)`` when the data records it (demos of
        :mod:`lightning_vrob.data.generate`), else its source's task group (the HDF5 file, the LeRobot task).

        Raises:
            ValueError: ``per_task`` < 1, or the dataset has fewer than two tasks.
        """
        if not is_int(per_task, 1):
            raise ValueError(f"per_task: expected an int >= 1, got {per_task!r}")
        groups: dict[tuple[str, int], list[int]] = {}
        for pos, info in enumerate(dataset.episodes):
            if info.benchmark_suite is not None and info.benchmark_task_id is not None:
                task = (str(info.benchmark_suite), int(info.benchmark_task_id))
            else:
                task = (str(info.task), -1)
            groups.setdefault(task, []).append(pos)
        rng = random.Random(seed)
        chosen: list[BankEpisode] = []
        for task in sorted(groups):
            positions = sorted(groups[task], key=lambda p: (dataset.episodes[p].path, dataset.episodes[p].key))
            picked = sorted(rng.sample(positions, min(per_task, len(positions))))
            for p in picked:
                info, g = dataset.episodes[p], dataset.episode_ids[p]
                name = f"{info.path.rsplit('/', 1)[-1]}/{info.key}"
                load = functools.partial(dataset.episode_frames, g)
                chosen.append(BankEpisode(task, info.instruction, name, load=load, length=int(info.length)))
        return cls(chosen, seed=seed)

    # ------------------------------------------------------------------------------------------- use
    def choose(self, spec: Any, instruction: str | None = None) -> BankEpisode:
        """The substitute demo of an evaluated episode: a demo of another task (another ``(suite, task_id)`` and,
        when given, another instruction), a function of the seed and the episode only.

        Raises:
            ValueError: no demo of another task is in the bank.
        """
        own = (str(spec.suite), int(spec.task_id))
        cands = [e for e in self.episodes if e.task != own and (instruction is None or e.instruction != instruction)]
        if not cands:
            raise ValueError(
                f"substitution_bank: no demo of a task other than {own} (instruction {instruction!r}) in the bank's "
                f"{len(self.episodes)} demos of tasks {sorted({e.task for e in self.episodes})}"
            )
        key = json.dumps([self.seed, spec.suite, int(spec.task_id), int(spec.init_state),
                          getattr(spec, "start", "fixed"), getattr(spec, "variant", None)])  # fmt: skip
        h = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big")
        return cands[h % len(cands)]

    def frame(self, spec: Any, view: str, step: int, instruction: str | None = None) -> np.ndarray:
        """The substitute frame ``(H, W, 3)`` uint8 of ``view`` after ``step`` control steps of the episode ``spec``.

        Raises:
            ValueError: an unknown view, a negative step, or no demo of another task.
        """
        if view not in VIEW_NAMES:
            raise ValueError(f"view: expected one of {list(VIEW_NAMES)}, got {view!r}")
        if not is_int(step, 0):
            raise ValueError(f"step: expected an int >= 0, got {step!r}")
        ep = self.choose(spec, instruction)
        return self._frames_of(ep)[view][min(int(step), ep.length - 1)]

    def _frames_of(self, ep: BankEpisode) -> Mapping[str, np.ndarray]:
        if ep.frames is not None:
            return ep.frames
        if ep.name not in self._loaded:
            assert ep.load is not None
            frames = ep.load()
            _check_frames(ep, frames)
            self._loaded[ep.name] = frames
            while len(self._loaded) > _KEEP_LOADED:  # episodes run a few at a time: keep those, drop the oldest
                self._loaded.popitem(last=False)
        self._loaded.move_to_end(ep.name)
        return self._loaded[ep.name]

    def describe(self) -> dict[str, Any]:
        """JSON-ready: the fingerprint, the seed and the demos per task."""
        tasks: dict[str, list[str]] = {}
        for e in self.episodes:
            tasks.setdefault(f"{e.task[0]}/{e.task[1]}", []).append(e.name)
        return {"fingerprint": self.fingerprint, "seed": self.seed, "demos": tasks}

    def __repr__(self) -> str:
        return (
            f"SubstitutionBank({len(self.episodes)} demos of {len({e.task for e in self.episodes})} tasks, "
            f"seed={self.seed}, fingerprint={self.fingerprint})"
        )
