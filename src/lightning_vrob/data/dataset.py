"""Multi-view action-chunk dataset over episode sources (LIBERO/robomimic HDF5 demos, LeRobot datasets).

One item of :class:`MultiViewChunkDataset` is one timestep ``t`` of one demonstration::

    item["views"]          {"third": (3,H,W), "wrist": (3,H,W)}  float32 in [0, 1], upright
    item["instruction"]    str
    item["actions"]        (T, A) float32   normalised actions t .. t+T-1
    item["proprio"]        (P,)   float32   proprio at t (raw by default; when use_proprio)
    item["action_is_pad"]  (T,)   bool      True where the chunk ran past the episode end
    item["episode_index"]  int              global episode id in the dataset
    item["frame_index"]    int              t

:func:`~lightning_vrob.data.datamodule.collate_batch` stacks items into the batch contract of
:mod:`lightning_vrob.batch`.

Episodes come from :mod:`lightning_vrob.data.sources` (:class:`~lightning_vrob.data.sources.hdf5.HDF5Source`,
:class:`~lightning_vrob.data.sources.lerobot.LeRobotSource`, any :class:`EpisodeSource`). Actions and proprio of
every episode are loaded into memory when the dataset is built (small); images are read lazily, with one HDF5
handle / video container per process, opened in the process that reads it (h5py and FFmpeg handles are not
fork-safe), unless ``cache_in_memory`` decodes them once up front.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from lightning_vrob._checks import is_int
from lightning_vrob.batch import VIEW_NAMES
from lightning_vrob.data.sources import (
    DataFormatError,
    EpisodeInfo,
    EpisodeSource,
    check_view_keys,
    open_sources,
)
from lightning_vrob.data.stats import ActionStats, as_action_stats, check_norm_mode

Stratify = Literal["task", "suite", "episode"]

__all__ = ["MultiViewChunkDataset", "resize_images", "to_chw_float"]


def _to_hw(size: int | Sequence[int] | None, name: str = "image_size") -> tuple[int, int] | None:
    if size is None:
        return None
    if is_int(size):
        hw = (size, size)
    elif isinstance(size, Sequence) and len(size) == 2 and all(is_int(s) for s in size):
        hw = (int(size[0]), int(size[1]))
    else:
        raise ValueError(f"{name}: expected an int or (height, width), got {size!r}")
    if min(hw) < 1:
        raise ValueError(f"{name}: expected positive sizes, got {size!r}")
    return hw


# ----------------------------------------------------------------------------------------------- dataset
def to_chw_float(img: np.ndarray, flip: bool) -> Tensor:
    """(H,W,3) uint8 -> (3,H,W) float32 in [0, 1], rotated 180° (``[::-1, ::-1]``) when ``flip``."""
    if flip:
        img = img[::-1, ::-1]
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)


def resize_images(x: Tensor, size: tuple[int, int] | None) -> Tensor:
    """Bilinear, anti-aliased resize of (..., 3, H, W) float images to ``size``; no-op when already that size."""
    if size is None or tuple(x.shape[-2:]) == tuple(size):
        return x
    lead = x.shape[:-3]
    y = F.interpolate(x.reshape(-1, *x.shape[-3:]), size=size, mode="bilinear", antialias=True, align_corners=False)
    return y.clamp_(0.0, 1.0).reshape(*lead, *y.shape[-3:])


class MultiViewChunkDataset(Dataset):
    """Timesteps of multi-view demonstrations with action chunks, in the batch-contract format.

    Args:
        paths: an ``.hdf5`` file, a directory of ``*.hdf5`` files, a LeRobot dataset directory, an
            :class:`EpisodeSource`, or a list of any of these.
        chunk_len: T, the number of future actions per item (t .. t+T-1). Past the episode end the chunk is
            padded by repeating the episode's last action (as OpenVLA-OFT does); ``action_is_pad`` marks those.
        view_keys: ``{"third": key, "wrist": key}``; HDF5 obs keys (default ``agentview_rgb``/``eye_in_hand_rgb``)
            or LeRobot feature keys (default: the published LIBERO layout the dataset has, see
            :data:`~lightning_vrob.data.sources.lerobot.LEROBOT_LAYOUTS`: ``observation.images.image`` with
            ``observation.images.wrist_image`` or ``observation.images.image2``, or openpi's ``image``/``wrist_image``).
        flip: rotate frames 180° (``[::-1, ::-1]``) once when reading; None = per source (True for LIBERO HDF5,
            which stores images upside down; False for LeRobot, whose LIBERO ports are already upright).
        image_size: resize views to this (H, W) (int = square); None keeps the stored size.
        use_proprio: include ``proprio`` (HDF5: ``concat(ee_states, gripper_states)``; LeRobot: the layout's,
            ``observation.state`` or openpi's ``state``).
        proprio_keys: keys concatenated into proprio (default per source, see above).
        action_key: HDF5 dataset / LeRobot feature with the actions (default ``actions`` / the layout's, ``action``
            or openpi's ``actions``).
        normalization: action normalisation mode: ``"bounds_q99"`` (OpenVLA: [q01, q99] -> [-1, 1], clipped),
            ``"bounds"``, ``"mean_std"`` or ``"none"``.
        raw_gripper: leave the last action dimension (the gripper, already in {-1, +1} in LIBERO) unnormalised,
            as OpenVLA does.
        proprio_normalization: mode for proprio; ``"none"`` (default) keeps raw proprio so a policy can take the
            env's proprio as is; None: same as ``normalization`` (the gripper rule does not apply to proprio).
        action_stats: precomputed statistics (an :class:`ActionStats`, its dict, or a JSON path) instead of
            computing them from these episodes; their own mode and unnormalised dims are used.
        proprio_stats: the same for proprio.
        cache_in_memory: decode every frame once (flipped and resized, kept as uint8) when the dataset is built.
            The fast path for small datasets; with ``image_size`` the cached frames are rounded to uint8
            after resizing, so values differ from the lazy path by at most 0.5/255.
        episodes: global episode ids to keep (default all); see :meth:`subset`.
        max_episodes_per_file: read only the first N demos of each HDF5 file (None: all); unlike ``episodes`` the
            others are not read at all, so the statistics are those of the N demos.

    Raises:
        ValueError: ``chunk_len < 1``, bad ``image_size``, ``view_keys`` or normalisation mode.
        FileNotFoundError: a path does not exist.
        MissingKeyError: a key is missing in a file (names the key, the file and the keys that exist).
        DataFormatError: inconsistent lengths or shapes, differing action dims, views of differing sizes
            across sources without ``image_size``.

    Example:
        >>> from lightning_vrob.data.synthetic import write_synthetic_libero_hdf5
        >>> import tempfile, pathlib
        >>> p = write_synthetic_libero_hdf5(pathlib.Path(tempfile.mkdtemp()) / "pick_demo.hdf5", num_demos=2, length=12)
        >>> ds = MultiViewChunkDataset(p, chunk_len=4, image_size=32)
        >>> item = ds[0]
        >>> tuple(item["views"]["third"].shape), tuple(item["actions"].shape), tuple(item["proprio"].shape)
        ((3, 32, 32), (4, 7), (8,))
    """

    def __init__(
        self,
        paths: str | Path | EpisodeSource | Sequence[str | Path | EpisodeSource],
        *,
        chunk_len: int = 8,
        view_keys: Mapping[str, str] | None = None,
        flip: bool | None = None,
        image_size: int | Sequence[int] | None = None,
        use_proprio: bool = True,
        proprio_keys: Sequence[str] | None = None,
        action_key: str | None = None,
        normalization: str = "bounds_q99",
        raw_gripper: bool = True,
        proprio_normalization: str | None = "none",
        action_stats: ActionStats | Mapping[str, Any] | str | Path | None = None,
        proprio_stats: ActionStats | Mapping[str, Any] | str | Path | None = None,
        cache_in_memory: bool = False,
        episodes: Sequence[int] | None = None,
        max_episodes_per_file: int | None = None,
    ) -> None:
        if not is_int(chunk_len, 1):
            raise ValueError(f"chunk_len: expected an int >= 1, got {chunk_len!r}")
        check_norm_mode(normalization, "normalization")
        if proprio_normalization is not None:
            check_norm_mode(proprio_normalization, "proprio_normalization")
        self.chunk_len = chunk_len
        self.image_size = _to_hw(image_size)
        self.use_proprio = use_proprio
        self.normalization = normalization
        self.sources = open_sources(
            paths,
            view_keys=check_view_keys(view_keys),
            action_key=action_key,
            proprio_keys=proprio_keys,
            use_proprio=use_proprio,
            max_episodes_per_file=max_episodes_per_file,
        )
        self._flip = [s.default_flip if flip is None else bool(flip) for s in self.sources]

        # global episode table: (source id, episode id within source)
        self._ep_src: list[tuple[int, int]] = [(si, e) for si, s in enumerate(self.sources) for e in range(len(s))]
        self.all_episodes: list[EpisodeInfo] = [self.sources[si].episodes[e] for si, e in self._ep_src]
        if not self.all_episodes:
            raise DataFormatError("the dataset has no episodes")
        adims = {self._actions(g).shape[1] for g in range(len(self._ep_src))}
        if len(adims) != 1:
            raise DataFormatError(f"action dims differ between sources: {sorted(adims)}")
        self.action_dim = adims.pop()
        self.proprio_dim: int | None = None
        if use_proprio:
            pdims = {self._proprio(g).shape[1] for g in range(len(self._ep_src))}  # type: ignore[union-attr]
            if len(pdims) != 1:
                raise DataFormatError(f"proprio dims differ between sources: {sorted(pdims)}")
            self.proprio_dim = pdims.pop()
        if self.image_size is None:
            for view in VIEW_NAMES:
                sizes = {s.image_shapes[view] for s in self.sources if view in s.image_shapes}
                if len(sizes) > 1:
                    raise DataFormatError(
                        f"view {view!r} has different sizes across sources {sorted(sizes)}; set image_size=..."
                    )

        # statistics over the whole dataset (all episodes), unless given
        all_ids = range(len(self._ep_src))
        stats = as_action_stats(action_stats)
        if stats is None:
            stats = ActionStats.compute(
                [self._actions(g) for g in all_ids],
                mode=normalization,
                unnormalized_dims=(self.action_dim - 1,) if raw_gripper else (),
            )
        elif stats.dim != self.action_dim:
            raise ValueError(f"action_stats: dimension {stats.dim} does not match the action dim {self.action_dim}")
        self.action_stats: ActionStats = stats
        self.proprio_stats: ActionStats | None = None
        if use_proprio:
            pstats = as_action_stats(proprio_stats)
            if pstats is None:
                pstats = ActionStats.compute(
                    [self._proprio(g) for g in all_ids],  # type: ignore[misc]
                    mode=proprio_normalization or normalization,
                )
            elif pstats.dim != self.proprio_dim:
                raise ValueError(
                    f"proprio_stats: dimension {pstats.dim} does not match the proprio dim {self.proprio_dim}"
                )
            self.proprio_stats = pstats

        # one slot per global episode; the list object is shared with subsets
        self._cache: list[dict[str, np.ndarray] | None] = [None] * len(self._ep_src)
        self._select(range(len(self._ep_src)) if episodes is None else episodes)
        if cache_in_memory:
            self.build_cache()

    # ------------------------------------------------------------------ index
    def _select(self, episodes: Sequence[int] | range) -> None:
        ids = np.asarray(list(episodes), dtype=np.int64)
        n = len(self._ep_src)
        if ids.size and (ids.min() < 0 or ids.max() >= n):
            raise IndexError(f"episodes: ids must be in [0, {n}), got {ids.tolist()}")
        self._sel = ids
        lengths = np.asarray([self.all_episodes[g].length for g in ids], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

    def _actions(self, g: int) -> np.ndarray:
        si, e = self._ep_src[g]
        return self.sources[si].actions(e)

    def _proprio(self, g: int) -> np.ndarray | None:
        si, e = self._ep_src[g]
        return self.sources[si].proprio(e)

    @property
    def episode_ids(self) -> list[int]:
        """Global episode ids in this dataset (a subset keeps the ids of its parent)."""
        return self._sel.tolist()

    @property
    def episodes(self) -> list[EpisodeInfo]:
        """Episodes in this dataset, in index order."""
        return [self.all_episodes[g] for g in self._sel]

    @property
    def num_episodes(self) -> int:
        return int(self._sel.size)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Map a dataset index to (global episode id, timestep t)."""
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"index {index} out of range for a dataset of {n} timesteps")
        pos = int(np.searchsorted(self._starts, index, side="right")) - 1
        return int(self._sel[pos]), int(index - self._starts[pos])

    def describe(self, index: int) -> dict[str, Any]:
        """(file, demo, t) of an index: ``{"path", "key", "t", "episode_index", "instruction"}``."""
        g, t = self.locate(index)
        info = self.all_episodes[g]
        return {"path": info.path, "key": info.key, "t": t, "episode_index": g, "instruction": info.instruction}

    def subset(self, episodes: Sequence[int]) -> MultiViewChunkDataset:
        """A dataset over the given global episode ids sharing sources, statistics and cache with this one."""
        out = copy.copy(self)
        out._select(episodes)
        return out

    # ------------------------------------------------------------------ statistics
    def set_stats(self, action_stats: Any = None, proprio_stats: Any = None) -> None:
        """Replace the normalisation statistics (e.g. with those restored from a checkpoint)."""
        if action_stats is not None:
            st = as_action_stats(action_stats)
            assert st is not None
            if st.dim != self.action_dim:
                raise ValueError(f"action_stats: dimension {st.dim} does not match the action dim {self.action_dim}")
            self.action_stats = st
        if proprio_stats is not None and self.use_proprio:
            ps = as_action_stats(proprio_stats)
            assert ps is not None
            if ps.dim != self.proprio_dim:
                raise ValueError(f"proprio_stats: dimension {ps.dim} does not match the proprio dim {self.proprio_dim}")
            self.proprio_stats = ps

    # ------------------------------------------------------------------ images
    def build_cache(self) -> None:
        """Decode every frame of the selected episodes once (flipped, resized, uint8 (L,3,H,W)); idempotent.

        The cache is shared with the datasets made by :meth:`subset`.
        """
        for g in self._sel.tolist():
            if self._cache[g] is not None:
                continue
            si, e = self._ep_src[g]
            raw = self.sources[si].read_episode(e)
            entry = {}
            for view in VIEW_NAMES:
                arr = raw[view]
                if arr.shape[0] != self.all_episodes[g].length:
                    info = self.all_episodes[g]
                    raise DataFormatError(
                        f"view {view!r} of {info.key!r} in {info.path!r} has {arr.shape[0]} frames, "
                        f"actions have {info.length}"
                    )
                if self._flip[si]:
                    arr = arr[:, ::-1, ::-1]
                chw = np.ascontiguousarray(arr.transpose(0, 3, 1, 2))
                if self.image_size is not None and tuple(chw.shape[-2:]) != self.image_size:
                    out = np.empty((chw.shape[0], 3, *self.image_size), dtype=np.uint8)
                    for s in range(0, chw.shape[0], 64):
                        x = torch.from_numpy(chw[s : s + 64]).float().div_(255.0)
                        y = resize_images(x, self.image_size).mul_(255.0).round_().to(torch.uint8)
                        out[s : s + 64] = y.numpy()
                    chw = out
                entry[view] = chw
            self._cache[g] = entry
        for s in self.sources:
            s.close()

    @property
    def cached(self) -> bool:
        return all(self._cache[g] is not None for g in self._sel.tolist())

    def episode_frames(self, g: int) -> dict[str, np.ndarray]:
        """Every frame of global episode ``g`` as stored, upright (flipped like the training views, not resized):
        ``{view: (L, H, W, 3) uint8}``. E.g. the substitution intervention's bank
        (:class:`~lightning_vrob.sim.rollout.SubstitutionBank`), which must show what the simulator renders.

        Raises:
            IndexError: ``g`` is no episode of the dataset's sources.
        """
        if not 0 <= int(g) < len(self._ep_src):
            raise IndexError(f"g: expected a global episode id in [0, {len(self._ep_src)}), got {g!r}")
        si, e = self._ep_src[int(g)]
        raw = self.sources[si].read_episode(e)
        if self._flip[si]:
            raw = {v: x[:, ::-1, ::-1] for v, x in raw.items()}
        return {v: np.ascontiguousarray(raw[v]) for v in VIEW_NAMES}

    def _views(self, g: int, t: int) -> dict[str, Tensor]:
        entry = self._cache[g]
        if entry is not None:
            return {v: torch.from_numpy(entry[v][t]).float().div_(255.0) for v in VIEW_NAMES}
        si, e = self._ep_src[g]
        raw = self.sources[si].read_frame(e, t)
        return {v: resize_images(to_chw_float(raw[v], self._flip[si]), self.image_size) for v in VIEW_NAMES}

    # ------------------------------------------------------------------ items
    def action_chunk(self, g: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw (unnormalised) action chunk (T, A) at (episode ``g``, t) and its pad mask (T,)."""
        acts = self._actions(g)
        idx = t + np.arange(self.chunk_len)
        pad = idx > acts.shape[0] - 1
        return acts[np.minimum(idx, acts.shape[0] - 1)], pad

    def __getitem__(self, index: int) -> dict[str, Any]:
        g, t = self.locate(int(index))
        chunk, pad = self.action_chunk(g, t)
        item: dict[str, Any] = {
            "views": self._views(g, t),
            "instruction": self.all_episodes[g].instruction,
            "actions": torch.from_numpy(np.asarray(self.action_stats.normalize(chunk), dtype=np.float32)),
            "action_is_pad": torch.from_numpy(pad),
            "episode_index": g,
            "frame_index": t,
        }
        if self.use_proprio:
            prop = self._proprio(g)[t]  # type: ignore[index]
            assert self.proprio_stats is not None
            item["proprio"] = torch.from_numpy(np.asarray(self.proprio_stats.normalize(prop), dtype=np.float32))
        return item

    # ------------------------------------------------------------------ probe sampling
    def probe_indices(
        self,
        n: int,
        draws: int = 1,
        seed: int = 0,
        *,
        window: tuple[float, float] = (0.25, 0.75),
        stratify: Stratify = "task",
    ) -> list[list[int]]:
        """Fixed, stratified samples of mid-episode frames for the offline probe.

        Each draw picks ``n`` distinct indices whose timesteps lie in the middle ``window`` of their episode
        (default the middle half). Groups (tasks, suites or episodes, see ``stratify``) are visited round-robin
        in a seeded order and, within a group, episodes in a seeded order, so every group gets ``n / #groups``
        frames (±1). The result depends only on ``(n, draws, seed, window, stratify)`` and the episodes.

        Args:
            n: frames per draw.
            draws: number of independent draws.
            seed: RNG seed.
            window: (lo, hi) fractions of the episode length; t in ``[floor(lo*L), ceil(hi*L))``.
            stratify: ``"task"`` (file for HDF5 / task for LeRobot), ``"suite"`` (directory / dataset root) or
                ``"episode"``.

        Returns:
            ``draws`` lists of ``n`` dataset indices.

        Raises:
            ValueError: ``n`` or ``draws`` < 1, a bad window or stratify, or fewer mid-episode frames than ``n``.
        """
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n: expected an int >= 1, got {n!r}")
        if not isinstance(draws, int) or draws < 1:
            raise ValueError(f"draws: expected an int >= 1, got {draws!r}")
        lo_f, hi_f = window
        if not 0.0 <= lo_f < hi_f <= 1.0:
            raise ValueError(f"window: expected 0 <= lo < hi <= 1, got {window!r}")
        if stratify not in ("task", "suite", "episode"):
            raise ValueError(f"stratify: expected 'task', 'suite' or 'episode', got {stratify!r}")
        ranges = []
        for info in self.episodes:
            lo = min(int(math.floor(lo_f * info.length)), info.length - 1)
            hi = max(lo + 1, min(info.length, int(math.ceil(hi_f * info.length))))
            ranges.append((lo, hi))
        total = sum(hi - lo for lo, hi in ranges)
        if n > total:
            raise ValueError(f"n: asked for {n} frames per draw, but only {total} mid-episode frames exist")
        groups: dict[str, list[int]] = {}
        for pos, info in enumerate(self.episodes):
            key = info.task if stratify == "task" else info.suite if stratify == "suite" else str(self._sel[pos])
            groups.setdefault(key, []).append(pos)
        names = sorted(groups)
        out: list[list[int]] = []
        for d in range(draws):
            rng = np.random.default_rng([int(seed), d])
            order = [names[i] for i in rng.permutation(len(names))]
            # per episode: a shuffled list of its mid-window timesteps, consumed without replacement
            pools = {pos: list(rng.permutation(np.arange(*ranges[pos]))) for pos in range(len(ranges))}
            queues = {k: [groups[k][i] for i in rng.permutation(len(groups[k]))] for k in order}
            cursor = dict.fromkeys(order, 0)
            picked: list[int] = []
            while len(picked) < n:
                progressed = False
                for k in order:
                    if len(picked) >= n:
                        break
                    q = queues[k]
                    for _ in range(len(q)):
                        pos = q[cursor[k] % len(q)]
                        cursor[k] += 1
                        if pools[pos]:
                            t = int(pools[pos].pop())
                            picked.append(int(self._starts[pos] + t))
                            progressed = True
                            break
                if not progressed:  # pragma: no cover - excluded by the total check above
                    break
            out.append(picked)
        return out

    def __repr__(self) -> str:
        kinds = sorted({s.kind for s in self.sources})
        return (
            f"{type(self).__name__}(episodes={self.num_episodes}, timesteps={len(self)}, sources={len(self.sources)} "
            f"{kinds}, chunk_len={self.chunk_len}, action_dim={self.action_dim}, proprio_dim={self.proprio_dim}, "
            f"image_size={self.image_size}, normalization={self.action_stats.mode!r}, cached={self.cached})"
        )
