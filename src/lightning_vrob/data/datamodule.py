"""LightningDataModule over :class:`~lightning_vrob.data.dataset.MultiViewChunkDataset`.

The train/val split is by episode (never by frame, so no validation frame has a near-duplicate neighbour in
training), deterministic in ``seed`` and stratified by task: episodes are shuffled within each task and
the validation episodes are taken round-robin across tasks. Normalisation statistics are computed once over
the whole dataset (all episodes, as OpenVLA does) and shared by both splits; they are exposed as
``action_stats`` / ``proprio_stats`` after :meth:`MultiViewDataModule.setup` and saved in the datamodule's
checkpoint state, so a resumed run keeps the statistics it was trained with.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from lightning.pytorch.utilities.model_helpers import is_overridden
from torch.utils.data import DataLoader
from typing_extensions import override

from lightning_vrob._checks import is_int
from lightning_vrob.batch import VIEW_NAMES
from lightning_vrob.data.augment import check_shift
from lightning_vrob.data.augment import random_shift as shift_images
from lightning_vrob.data.dataset import MultiViewChunkDataset
from lightning_vrob.data.sampling import ResumableDataLoader, ResumableShuffleSampler, stream_seed
from lightning_vrob.data.sources import EpisodeInfo, EpisodeSource
from lightning_vrob.data.stats import ActionStats, as_action_stats, check_norm_mode

_SHIFT_STREAM = 1
"""Stream id of the random-shift generator (seeded from ``(seed, stream)``, independent of the data order's)."""


class NotSetUpError(RuntimeError, AttributeError):
    """A datamodule attribute was read before ``setup()`` (an AttributeError too, so ``getattr(dm, name, None)``
    returns the default)."""


def _plain(value: Any) -> Any:
    """Paths -> str, sequences -> lists, sources -> their repr: values safe for ``torch.load(weights_only=True)``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Sequence):
        return [_plain(v) for v in value]
    return repr(value)


def collate_batch(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack dataset items into the batch contract.

    Returns:
        ``{"views": {"third": (B,3,H,W), "wrist": (B,3,H,W)}, "instruction": list[str], "actions": (B,T,A),
        "proprio": (B,P)}`` (``proprio`` when every item has it) plus ``action_is_pad`` (B,T) bool and
        ``episode_index`` / ``frame_index`` (B,) long when the items carry them.

    Raises:
        ValueError: an empty list of items.
    """
    if not items:
        raise ValueError("collate_batch: got an empty list of items")
    batch: dict[str, Any] = {
        "views": {v: torch.stack([it["views"][v] for it in items]) for v in VIEW_NAMES},
        "instruction": [str(it["instruction"]) for it in items],
        "actions": torch.stack([torch.as_tensor(it["actions"]) for it in items]),
    }
    if all(it.get("proprio") is not None for it in items):
        batch["proprio"] = torch.stack([torch.as_tensor(it["proprio"]) for it in items])
    if all("action_is_pad" in it for it in items):
        batch["action_is_pad"] = torch.stack([torch.as_tensor(it["action_is_pad"]) for it in items])
    for key in ("episode_index", "frame_index"):
        if all(key in it for it in items):
            batch[key] = torch.as_tensor([int(it[key]) for it in items], dtype=torch.long)
    return batch


def split_episodes(episodes: Sequence[EpisodeInfo], val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Deterministic, task-stratified split of episode ids ``0..len(episodes)-1`` into (train, val).

    ``round(val_fraction * N)`` episodes (at least 1 when ``val_fraction > 0`` and N >= 2, never all) go to
    validation, taken round-robin across tasks from per-task shuffles.

    Raises:
        ValueError: ``val_fraction`` outside [0, 1).
    """
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ValueError(f"val_fraction: expected a value in [0, 1), got {val_fraction!r}")
    n = len(episodes)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0
    if n_val == 0:
        return list(range(n)), []
    rng = np.random.default_rng(int(seed))
    groups: dict[str, list[int]] = {}
    for i, ep in enumerate(episodes):
        groups.setdefault(ep.task, []).append(i)
    names = sorted(groups)
    names = [names[i] for i in rng.permutation(len(names))]
    queues = {k: [groups[k][i] for i in rng.permutation(len(groups[k]))] for k in names}
    val: list[int] = []
    depth = 0
    while len(val) < n_val:
        for k in names:
            if depth < len(queues[k]) and len(val) < n_val:
                val.append(queues[k][depth])
        depth += 1
    val_set = set(val)
    return [i for i in range(n) if i not in val_set], sorted(val)


class MultiViewDataModule(LightningDataModule):
    """Multi-view demonstrations (LIBERO HDF5 or LeRobot) as batch-contract dicts for training and validation.

    Args:
        paths: ``.hdf5`` file(s), directories of them, LeRobot dataset directories (see
            :class:`~lightning_vrob.data.dataset.MultiViewChunkDataset`).
        batch_size: training batch size.
        num_workers: DataLoader workers (0: load in the main process).
        chunk_len: T, actions per item (padded at the episode end by repeating the last action).
        image_size: resize views to (H, W) (int = square); None keeps the stored size.
        val_fraction: fraction of episodes held out for validation (split by episode, stratified by task).
        normalization: ``"bounds_q99"`` (OpenVLA), ``"bounds"``, ``"mean_std"`` or ``"none"``.
        raw_gripper: leave the gripper (last action dim) unnormalised.
        proprio_normalization: proprio mode; ``"none"`` (default) feeds raw proprio, so a policy can take the
            env's proprio as is at rollout time; None: same as ``normalization`` (then the policy must normalise
            env proprio with :attr:`proprio_stats` too).
        use_proprio: include ``proprio`` in batches.
        view_keys: ``{"third": key, "wrist": key}`` dataset keys of the two views (None: HDF5 ``agentview_rgb`` /
            ``eye_in_hand_rgb``; LeRobot: the published LIBERO layout found, see
            :data:`~lightning_vrob.data.sources.lerobot.LEROBOT_LAYOUTS`; the layout picked is logged).
        proprio_keys: keys concatenated into proprio (None: per format / layout default).
        action_key: the action key (None: ``actions`` for HDF5; for LeRobot the layout's, ``action`` or ``actions``).
        flip: rotate frames 180° once (None: True for LIBERO HDF5, False for LeRobot).
        cache_in_memory: decode all frames once in :meth:`setup` (fast path for small datasets / CPU training).
        seed: seed of the episode split, of the training data order and of ``random_shift``. The order is a
            permutation per epoch drawn from ``(seed, epoch)`` (not from the global RNG, so SFT, Fast-AT and View
            Swap runs of one seed see the same batches) and resumes mid-epoch exactly from a checkpoint (see
            :mod:`lightning_vrob.data.sampling`).
        action_stats: statistics to use instead of computing them (dict from ``ActionStats.to_dict`` or a JSON path).
        proprio_stats: the same for proprio.
        val_batch_size: validation batch size (None: ``batch_size``).
        pin_memory: DataLoader ``pin_memory``.
        persistent_workers: keep workers alive between epochs (None: ``num_workers > 0``).
        drop_last: drop the last incomplete training batch.
        random_shift: per-view random-shift augmentation of training batches (DrQ / robomimic): each view of each
            sample is padded by this many pixels (edge pixels repeated) and cropped back to its size at a random
            offset (see :func:`~lightning_vrob.data.augment.random_shift`). Applied in
            :meth:`on_after_batch_transfer` while ``trainer.training`` only (never to validation batches, probe
            batches or rollouts), so callbacks that edit the batch in ``on_train_batch_start`` (Fast-AT, View
            Swap) see the augmented views. The offsets come from a generator of their own seeded from ``seed``
            (saved in checkpoints), not from the global RNG: runs of one seed get the same augmentation whatever
            else draws random numbers. 0 (default): off.
        max_episodes_per_file: read only the first N demos of each HDF5 file (None: all); the recipe sets it to
            ``episodes_per_task`` for generated demos, whose cache may hold more from an earlier, larger run.

    Raises:
        ValueError: invalid ``batch_size``, ``num_workers``, ``val_fraction``, ``chunk_len``, ``random_shift``,
            ``max_episodes_per_file`` or normalisation mode.

    Example:
        >>> import tempfile, pathlib
        >>> from lightning_vrob.data.synthetic import write_synthetic_libero_suite
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = write_synthetic_libero_suite(d, num_tasks=2, num_demos=3, length=12, image_size=32)
        >>> dm = MultiViewDataModule(d, batch_size=4, val_fraction=0.34)
        >>> dm.setup("fit")
        >>> batch = next(iter(dm.train_dataloader()))
        >>> tuple(batch["actions"].shape), dm.action_stats.mode
        ((4, 8, 7), 'bounds_q99')
    """

    def __init__(
        self,
        paths: str | Path | EpisodeSource | Sequence[str | Path | EpisodeSource],
        batch_size: int = 8,
        num_workers: int = 0,
        chunk_len: int = 8,
        image_size: int | tuple[int, int] | None = None,
        val_fraction: float = 0.1,
        normalization: str = "bounds_q99",
        raw_gripper: bool = True,
        proprio_normalization: str | None = "none",
        use_proprio: bool = True,
        view_keys: dict[str, str] | None = None,
        proprio_keys: Sequence[str] | None = None,
        action_key: str | None = None,
        flip: bool | None = None,
        cache_in_memory: bool = False,
        seed: int = 0,
        action_stats: Mapping[str, Any] | str | Path | None = None,
        proprio_stats: Mapping[str, Any] | str | Path | None = None,
        val_batch_size: int | None = None,
        pin_memory: bool = False,
        persistent_workers: bool | None = None,
        drop_last: bool = False,
        random_shift: int = 0,
        max_episodes_per_file: int | None = None,
    ) -> None:
        super().__init__()
        check_shift(random_shift, "random_shift")
        for name, value, lo in (("batch_size", batch_size, 1), ("num_workers", num_workers, 0)):
            if not is_int(value, lo):
                raise ValueError(f"{name}: expected an int >= {lo}, got {value!r}")
        if max_episodes_per_file is not None and not is_int(max_episodes_per_file, 1):
            raise ValueError(f"max_episodes_per_file: expected None or an int >= 1, got {max_episodes_per_file!r}")
        if val_batch_size is not None and not is_int(val_batch_size, 1):
            raise ValueError(f"val_batch_size: expected an int >= 1 or None, got {val_batch_size!r}")
        if not is_int(chunk_len, 1):
            raise ValueError(f"chunk_len: expected an int >= 1, got {chunk_len!r}")
        if not 0.0 <= float(val_fraction) < 1.0:
            raise ValueError(f"val_fraction: expected a value in [0, 1), got {val_fraction!r}")
        check_norm_mode(normalization, "normalization")
        if proprio_normalization is not None:
            check_norm_mode(proprio_normalization, "proprio_normalization")
        # hyper-parameters with paths as str: checkpoints must load with torch.load(weights_only=True)
        hparams = {
            "paths": _plain(paths),
            "batch_size": batch_size,
            "num_workers": num_workers,
            "chunk_len": chunk_len,
            "image_size": _plain(image_size),
            "val_fraction": float(val_fraction),
            "normalization": normalization,
            "raw_gripper": raw_gripper,
            "proprio_normalization": proprio_normalization,
            "use_proprio": use_proprio,
            "view_keys": _plain(view_keys),
            "proprio_keys": _plain(proprio_keys),
            "action_key": action_key,
            "flip": flip,
            "cache_in_memory": cache_in_memory,
            "seed": seed,
            "val_batch_size": val_batch_size,
            "pin_memory": pin_memory,
            "persistent_workers": persistent_workers,
            "drop_last": drop_last,
            "random_shift": random_shift,
            "max_episodes_per_file": max_episodes_per_file,
        }
        self.save_hyperparameters(hparams, logger=False)
        self.paths = paths
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.chunk_len = chunk_len
        self.image_size = image_size
        self.val_fraction = float(val_fraction)
        self.normalization = normalization
        self.raw_gripper = raw_gripper
        self.proprio_normalization = proprio_normalization
        self.use_proprio = use_proprio
        self.view_keys = view_keys
        self.proprio_keys = proprio_keys
        self.action_key = action_key
        self.flip = flip
        self.cache_in_memory = cache_in_memory
        self.seed = seed
        self.val_batch_size = val_batch_size or batch_size
        self.pin_memory = pin_memory
        self.persistent_workers = num_workers > 0 if persistent_workers is None else bool(persistent_workers)
        self.drop_last = drop_last
        self.random_shift = random_shift
        self.max_episodes_per_file = max_episodes_per_file
        self._shift_rng = torch.Generator().manual_seed(stream_seed(seed, _SHIFT_STREAM))
        self._given_action_stats = as_action_stats(action_stats)
        self._given_proprio_stats = as_action_stats(proprio_stats)
        self._train_sampler: ResumableShuffleSampler | None = None
        self.dataset: MultiViewChunkDataset | None = None
        self.train_dataset: MultiViewChunkDataset | None = None
        self.val_dataset: MultiViewChunkDataset | None = None
        self.collate_fn = collate_batch

    # ------------------------------------------------------------------ setup
    @override
    def setup(self, stage: str | None = None) -> None:
        """Index the episodes (once), compute or load statistics, split by episode, optionally cache frames."""
        if self.dataset is not None:
            return
        full = MultiViewChunkDataset(
            self.paths,
            chunk_len=self.chunk_len,
            view_keys=self.view_keys,
            flip=self.flip,
            image_size=self.image_size,
            use_proprio=self.use_proprio,
            proprio_keys=self.proprio_keys,
            action_key=self.action_key,
            normalization=self.normalization,
            raw_gripper=self.raw_gripper,
            proprio_normalization=self.proprio_normalization,
            action_stats=self._given_action_stats,
            proprio_stats=self._given_proprio_stats,
            cache_in_memory=self.cache_in_memory,
            max_episodes_per_file=self.max_episodes_per_file,
        )
        train_ids, val_ids = split_episodes(full.all_episodes, self.val_fraction, self.seed)
        self.dataset = full
        self.train_dataset = full.subset(train_ids)
        self.val_dataset = full.subset(val_ids) if val_ids else None

    def _require_setup(self, what: str) -> MultiViewChunkDataset:
        if self.dataset is None:
            raise NotSetUpError(f"MultiViewDataModule.{what}: call setup() first")
        return self.dataset

    @property
    def action_stats(self) -> ActionStats:
        """Action normalisation statistics (after :meth:`setup`)."""
        return self._require_setup("action_stats").action_stats

    @property
    def proprio_stats(self) -> ActionStats | None:
        """Proprio normalisation statistics (after :meth:`setup`; None without proprio)."""
        return self._require_setup("proprio_stats").proprio_stats

    @property
    def train_init_states(self) -> frozenset[tuple[str, int, int]] | None:
        """Where the training episodes started: ``{(benchmark_suite, task_id, init_state), ...}`` (after setup).

        None when any training episode does not record its start (LIBERO's own files, LeRobot datasets); only
        demos written by :mod:`lightning_vrob.data.generate` record it. The closed-loop evaluation reads this
        to refuse evaluating training episodes.
        """
        self._require_setup("train_init_states")
        assert self.train_dataset is not None
        starts = [ep.start for ep in self.train_dataset.episodes]
        if any(s is None for s in starts):
            return None
        return frozenset(s for s in starts if s is not None)

    @property
    def train_instructions(self) -> frozenset[str]:
        """The training episodes' instructions (after setup). The closed-loop evaluation picks the LIBERO instruction
        convention they follow and checks every evaluated task's instruction against them
        (:mod:`lightning_vrob.sim.instructions`)."""
        self._require_setup("train_instructions")
        assert self.train_dataset is not None
        return frozenset(ep.instruction for ep in self.train_dataset.episodes)

    @property
    def render_details(self) -> frozenset[str]:
        """The mesh details the training frames were rendered at (after setup): ``{"full"}`` for data made
        elsewhere, ``{"faces<=N"}`` for demos generated at reduced detail. The closed-loop evaluation compares its
        own render detail with this."""
        self._require_setup("render_details")
        assert self.train_dataset is not None
        return frozenset(ep.render_detail for ep in self.train_dataset.episodes)

    @property
    def action_dim(self) -> int:
        return self._require_setup("action_dim").action_dim

    @property
    def proprio_dim(self) -> int | None:
        return self._require_setup("proprio_dim").proprio_dim

    # ------------------------------------------------------------------ loaders
    def _loader(
        self,
        ds: MultiViewChunkDataset,
        batch_size: int,
        drop_last: bool,
        sampler: ResumableShuffleSampler | None = None,
    ) -> DataLoader:
        return (ResumableDataLoader if sampler is not None else DataLoader)(
            ds,
            batch_size=batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=collate_batch,
            pin_memory=self.pin_memory,
            drop_last=drop_last,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
        )

    @override
    def train_dataloader(self) -> DataLoader:
        """Shuffled training batches in a per-epoch order drawn from ``(seed, epoch)``, resumable mid-epoch."""
        self._require_setup("train_dataloader")
        assert self.train_dataset is not None
        n = len(self.train_dataset)
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        full = n - n % self.batch_size if self.drop_last else n
        self._train_sampler = ResumableShuffleSampler(n, self.seed, epoch=epoch, epoch_samples=full)
        return self._loader(self.train_dataset, self.batch_size, self.drop_last, self._train_sampler)

    @override
    def val_dataloader(self) -> DataLoader | list:
        """The validation loader, or an empty list (Lightning then skips validation) when ``val_fraction == 0``."""
        self._require_setup("val_dataloader")
        if self.val_dataset is None:
            return []
        return self._loader(self.val_dataset, self.val_batch_size, drop_last=False)

    def probe_batches(self, n: int, draws: int = 1, seed: int = 0, split: str = "val") -> list[dict[str, Any]]:
        """Collated batches of the fixed, stratified mid-episode probe sample (see ``probe_indices``).

        Args:
            n: frames per batch.
            draws: number of batches (independent draws).
            seed: sampling seed.
            split: ``"val"`` (falls back to train when there is no validation split), ``"train"`` or ``"all"``.
        """
        self._require_setup("probe_batches")
        if split not in ("val", "train", "all"):
            raise ValueError(f"split: expected 'val', 'train' or 'all', got {split!r}")
        ds = {"val": self.val_dataset or self.train_dataset, "train": self.train_dataset, "all": self.dataset}[split]
        assert ds is not None
        return [collate_batch([ds[i] for i in idx]) for idx in ds.probe_indices(n, draws, seed)]

    # ------------------------------------------------------------------ augmentation
    @override
    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """For a training batch: count it as consumed (exact mid-epoch resume) and random-shift each view
        (``random_shift > 0``). Validation, probe and rollout inputs are left alone.

        Lightning calls only the datamodule's hook when both define one; the LightningModule's own
        ``on_after_batch_transfer``, if it has one, is called here afterwards, so it keeps working.
        """
        trainer = self.trainer
        if trainer is not None and trainer.training and isinstance(batch, dict):
            if self._train_sampler is not None:
                self._train_sampler.advance(len(batch["instruction"]))
            if self.random_shift > 0:
                views = batch["views"]
                batch["views"] = {v: shift_images(views[v], self.random_shift, self._shift_rng) for v in views}
        module = trainer.lightning_module if trainer is not None else None
        if module is not None and is_overridden("on_after_batch_transfer", module):
            batch = module.on_after_batch_transfer(batch, dataloader_idx)
        return batch

    # ------------------------------------------------------------------ checkpoint state
    @override
    def state_dict(self) -> dict[str, Any]:
        """Normalisation statistics, the episode split and the augmentation RNG (stored in Lightning checkpoints)."""
        state: dict[str, Any] = {"random_shift_rng": self._shift_rng.get_state()}
        if self.dataset is None:
            if self._given_action_stats is not None:
                state["action_stats"] = self._given_action_stats.to_dict()
            if self._given_proprio_stats is not None:
                state["proprio_stats"] = self._given_proprio_stats.to_dict()
            return state
        assert self.train_dataset is not None
        state.update(
            {
                "action_stats": self.dataset.action_stats.to_dict(),
                "proprio_stats": None if self.dataset.proprio_stats is None else self.dataset.proprio_stats.to_dict(),
                "train_episodes": self.train_dataset.episode_ids,
                "val_episodes": [] if self.val_dataset is None else self.val_dataset.episode_ids,
            }
        )
        return state

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the statistics of a checkpoint (applied now if set up, else used by :meth:`setup`) and the
        augmentation RNG (checkpoints written before it existed keep the freshly seeded one)."""
        rng_state = state_dict.get("random_shift_rng")
        if rng_state is not None:
            self._shift_rng.set_state(torch.as_tensor(rng_state, dtype=torch.uint8))
        a = state_dict.get("action_stats")
        p = state_dict.get("proprio_stats")
        if a is not None:
            self._given_action_stats = ActionStats.from_dict(a)
        if p is not None:
            self._given_proprio_stats = ActionStats.from_dict(p)
        for ds in (self.dataset, self.train_dataset, self.val_dataset):
            if ds is not None:
                ds.set_stats(
                    self._given_action_stats if a is not None else None,
                    self._given_proprio_stats if p is not None else None,
                )

    @override
    def teardown(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            for s in self.dataset.sources:
                s.close()
