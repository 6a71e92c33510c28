r"""
View-reliance probe
===================

:class:`ViewRelianceProbe` measures, on a fixed probe set of training frames, how much the action loss
depends on each camera view, cheaply and at every validation, so view collapse can be watched as it
emerges between expensive closed-loop evaluations. It is the Appendix C protocol of the view-collapse paper
(Waseda, Kurita and Echizen, "Does Adversarial Training Improve Generalization in Multi-View VLAs? Revealing and
Mitigating View Collapse"):

- **per-view adversarial sensitivity**: ``dloss_v = loss(x + delta_v) - loss(x)`` where ``delta_v`` is the
  Fast-AT attack (:func:`lightning_vrob.attacks.fgsm_rs`: one step, ``eps = 2/255``, step ``eps``, uniform
  random start) restricted to view ``v``; over 3 fixed draws x 128 frames it reports the means, the mean
  paired difference ``d = dloss_third - dloss_wrist``, its paired t-statistic and the fraction of frames
  with ``dloss_third > dloss_wrist``;
- **input-gradient share** of the third view,
  ``sum |dL/dx_third|_1 / (sum |dL/dx_third|_1 + sum |dL/dx_wrist|_1)`` over the probe set at the clean input
  (the paper's "third-person share of the visual input-gradient");
- **black-out loss increase** of each view (``loss`` with one view blacked out minus clean loss) and
  ``blackout_share_third = bt+ / (bt+ + bw+)`` with ``b+ = max(b, 0)``.

:class:`~lightning_vrob.callbacks.collapse_alarm.CollapseAlarm` watches the probe's shares and acts (warn, stop,
raise the View Swap probability) when one view's share stays outside a band for several consecutive validations.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch import Tensor
from torch.utils.data import Dataset, default_collate
from tqdm import tqdm
from typing_extensions import override

from lightning_vrob._checks import is_real
from lightning_vrob.attacks import NORMS, fgsm_rs
from lightning_vrob.batch import batch_to_device, concat_batches, replace_views, slice_batch, validate_batch
from lightning_vrob.callbacks._common import (
    NamedCallback,
    check_protocol,
    float32_block,
    fork_rng_for,
    module_mode,
    warn_if_metrics_collide,
)
from lightning_vrob.callbacks._schedule import mix_seed, validate_int
from lightning_vrob.conditions import VIEW_NAMES
from lightning_vrob.metrics import paired_stats_from_sums
from lightning_vrob.views import apply_intervention

PROBE_METRICS: tuple[str, ...] = (
    "val/probe/dloss_third",
    "val/probe/dloss_wrist",
    "val/probe/d_mean",
    "val/probe/t_stat",
    "val/probe/frac_third_gt_wrist",
    "val/probe/grad_share_third",
    "val/probe/blackout_dloss_third",
    "val/probe/blackout_dloss_wrist",
)
"""The probe's metric names (public API: loggers, ``CollapseAlarm`` and the report read them). It also logs
``val/probe/clean_loss``, ``val/probe/blackout_share_third``, ``val/probe/seconds`` and ``val/probe/cost_fraction``."""

_FLOAT_DTYPES = (torch.float32, torch.float64)
_PREFIX = "val/probe"

# indices of the reduced sums
_N, _SUM_T, _SUM_W, _SUM_D, _SUM_D2, _N_POS, _G_T, _G_W, _BO_T, _BO_W, _CLEAN = range(11)
_NUM_SUMS = 11


def _supports_reduction(fn: Callable[..., Any]) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return "reduction" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def _compact_views(batch: dict[str, Any]) -> dict[str, Any]:
    """Store views as uint8 when that is lossless (frames decoded from 8-bit images), to keep the cache small."""
    views = {}
    for n, t in batch["views"].items():
        q = (t * 255.0).round()
        views[n] = q.to(torch.uint8) if torch.equal(q / 255.0, t) else t
    return replace_views(batch, views)


class ViewRelianceProbe(NamedCallback):
    r"""Per-view sensitivity, input-gradient share and black-out loss on a fixed probe set, every validation.

    The probe set is fixed at ``setup``: ``draws`` independent draws of ``per_draw`` frames (paper: 3 x 128
    mid-episode frames, stratified across suites) from ``dataset``, or from ``trainer.datamodule.train_dataset``
    when ``dataset`` is None. If that dataset has a ``probe_indices(per_draw, draws=draws, seed=seed)`` method it
    picks the frames (:class:`~lightning_vrob.data.dataset.MultiViewChunkDataset` takes mid-episode frames,
    stratified round-robin over tasks); otherwise each draw is a uniform sample without replacement. The frames
    are loaded once and kept on the CPU (as uint8 when that is lossless: ``2 * 3 * H * W`` bytes per frame, 115
    MB for 384 frames at 224 px). The chosen frame indices are saved in checkpoints and a resumed run probes the
    same frames. With ``at_start=True`` it also probes once before the first training step (the paper's
    "Initialization" row), logged at step 0 straight to the trainer's loggers.

    At the end of each selected validation epoch (not during sanity checking) every rank probes its own
    shard of the set, the sums are reduced with one ``trainer.strategy.reduce(..., "sum")`` and these are
    logged with ``pl_module.log`` (identical on all ranks):

    - ``val/probe/dloss_third``, ``val/probe/dloss_wrist``: mean loss increase under the one-step attack of
      one view (the same :func:`~lightning_vrob.attacks.fgsm_rs` as Fast-AT, ``target_views=(view,)``);
    - ``val/probe/d_mean``, ``val/probe/t_stat``, ``val/probe/frac_third_gt_wrist``: mean, paired
      t-statistic and sign fraction of ``d = dloss_third - dloss_wrist`` (pooled over all draws);
    - ``val/probe/grad_share_third``: ``sum |g_third|_1 / (sum |g_third|_1 + sum |g_wrist|_1)`` of the clean
      loss' input gradient (``0.5`` when neither view has gradient);
    - ``val/probe/blackout_dloss_third``, ``val/probe/blackout_dloss_wrist``: mean loss increase with the view
      blacked out; ``val/probe/blackout_share_third`` their positive-part share (nan if neither is positive);
    - ``val/probe/clean_loss``, ``val/probe/seconds`` and ``val/probe/cost_fraction`` (probe time / time of
      the validation loop's batches on this rank).

    How it computes: the policy protocol's ``pl_module.action_loss(batch)`` gives a mean. When it accepts
    ``reduction="none"`` (checked with :mod:`inspect`; :class:`~lightning_vrob.module.MultiViewVLAModule`
    does) per-sample losses come from one call per batch, otherwise from one call per sample (slower). The
    attack ascends the mean of those per-sample losses: unless samples interact (BatchNorm in training mode),
    the sign (l_inf) or per-sample normalised (l2) step of a mean equals that of each sample's own loss.
    Every loss evaluation of a batch re-seeds the global RNG with the same seed (inside a fork of the RNG), so
    stochastic losses (dropout masks, flow matching noise and times) compare like with like and the training
    RNG stream is left exactly as it was. The probe runs under ``torch.inference_mode(False)`` and
    ``torch.enable_grad()`` on clones of the cached frames (Lightning's validation runs in inference mode); it
    restores every submodule's train/eval flag and BatchNorm statistics and never touches parameter ``.grad``
    (gradients are taken with ``torch.autograd.grad`` w.r.t. the inputs only, and the unwrapped module is
    called, so no DDP hook fires).

    Precision: by default (``float32=True``) the losses and gradients are computed in float32 with autocast
    off (and TF32 off on CUDA), whatever the trainer's precision: late in training App. C's per-view loss
    differences are ~1e-5, below the rounding of bf16 predictions (~3 significant digits), and the probe is
    meant to measure them, not the rounding. This needs float32 weights (``bf16-mixed`` keeps them); under a
    ``*-true`` half precision the probe warns once and runs in the trainer's precision context, as it does
    with ``float32=False``. On a GPU, true float32 runs without tensor cores: expect the probe to take a few
    times longer than under bf16 autocast.

    Mode: by default (``model_mode="train"``) the probe runs the module in training mode (``module.train()``),
    the mode :class:`~lightning_vrob.callbacks.fast_at.FastATCallback` attacks in by default, so the probe's
    attack is the training attack (App. C: "the same implementation as in training"); dropout masks are the
    same for every loss of a frame (re-seeded RNG) and BatchNorm statistics are restored. Use
    ``model_mode="eval"`` for the deterministic eval-mode network (and for models with BatchNorm layers that
    are in training mode, whose batch statistics make a frame's values depend on its probe batch).

    Cost: per probe frame, three forward+backward passes (clean gradient, two attacks) and four forward
    passes (two attacked, two black-outs). Measured on a CPU with the ``"cnn"`` backbone at 128 px, one probe
    frame cost as much as 7.2 validation frames: the default 3 x 128 set costs what ~2,800 validation frames
    cost, so it stays within 5% of a validation epoch of >= ~55k frames. For smaller validation sets lower
    ``per_draw``/``draws`` or raise ``every_n_epochs``; ``val/probe/cost_fraction`` reports the ratio each time.

    Args:
        dataset: the frames to probe: a map-style dataset of sample dicts (the batch contract without the
            batch dimension), or a sequence of ready batch dicts (then used as-is, ``draws``/``per_draw``
            ignored); None takes ``trainer.datamodule.train_dataset``.
        draws: number of independent probe draws (paper: 3).
        per_draw: frames per draw (paper: 128).
        eps: attack radius in pixel units (paper: ``2/255``).
        alpha: attack step size (None: ``eps``, the paper's setting).
        norm: ``"linf"`` (paper) or ``"l2"``.
        batch_size: frames per forward pass.
        every_n_epochs: during ``fit``, probe at validations of epochs where ``(epoch + 1) % every_n_epochs == 0``
            (``trainer.validate`` always probes).
        seed: seed of the probe-set draws, the random starts and the loss RNG.
        collate_fn: turns a list of samples into a batch (None: ``torch.utils.data.default_collate``).
        model_mode: ``"train"`` (training mode, as the Fast-AT attack; default) or ``"eval"``; see "Mode".
        float32: compute in float32 with autocast off (default) or in the trainer's precision context; see
            "Precision".
        at_start: also probe once at the start of ``fit`` when no optimiser step has been taken (step 0; not on
            a resumed run), logged to the loggers at step 0 and kept in :attr:`history`.
        progress_bar: show a tqdm bar over the probe batches on global rank zero; None (default) shows it
            when the trainer shows its own progress bar.
        name: tells several probes in one Trainer apart: their metrics are logged as ``val/probe/<name>/...``
            (None: ``val/probe/...``, the names above) and their state is saved under their own key.

    Raises:
        ValueError: an argument is out of range (the message names it and its value), or at ``setup`` the
            probe set cannot be built (no dataset, too few frames, samples breaking the batch contract).
        MisconfigurationException: at ``setup``, the LightningModule has no ``action_loss``.

    Example:
        >>> import torch, lightning as L
        >>> from lightning_vrob.module import MultiViewVLAModule
        >>> frames = [{"views": {"third": torch.rand(3, 32, 32), "wrist": torch.rand(3, 32, 32)},
        ...            "instruction": "pick up the bowl", "actions": torch.zeros(8, 7), "proprio": torch.zeros(8)}
        ...           for _ in range(16)]
        >>> probe = ViewRelianceProbe(frames, draws=1, per_draw=8, batch_size=8)
        >>> model = MultiViewVLAModule(backbone="cnn", image_size=32, hidden_size=32, head_mlp_dim=32)
        >>> trainer = L.Trainer(callbacks=[probe], max_epochs=1, limit_train_batches=1, limit_val_batches=1,
        ...                     logger=False, enable_checkpointing=False, enable_progress_bar=False,
        ...                     enable_model_summary=False)
        >>> val = torch.utils.data.DataLoader(frames[:4], batch_size=4)
        >>> _ = trainer.validate(model, val, verbose=False)
        >>> sorted(k for k in trainer.callback_metrics if k.startswith("val/probe/grad"))
        ['val/probe/grad_share_third']
    """

    metrics_root = _PREFIX

    def __init__(
        self,
        dataset: Dataset | Sequence[Mapping[str, Any]] | None = None,
        draws: int = 3,
        per_draw: int = 128,
        eps: float = 2 / 255,
        alpha: float | None = None,
        norm: Literal["linf", "l2"] = "linf",
        batch_size: int = 32,
        every_n_epochs: int = 1,
        seed: int = 0,
        collate_fn: Callable[[list[Any]], Any] | None = None,
        model_mode: Literal["train", "eval"] = "train",
        float32: bool = True,
        at_start: bool = False,
        progress_bar: bool | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__(name)
        self._draws = validate_int("draws", draws, minimum=1)
        self._per_draw = validate_int("per_draw", per_draw, minimum=1)
        self._batch_size = validate_int("batch_size", batch_size, minimum=1)
        self._every_n_epochs = validate_int("every_n_epochs", every_n_epochs, minimum=1)
        self._seed = validate_int("seed", seed, minimum=0)
        if model_mode not in ("train", "eval"):
            raise ValueError(f"model_mode: expected 'train' or 'eval', got {model_mode!r}")
        for name, flag in (("float32", float32), ("at_start", at_start)):
            if not isinstance(flag, bool):
                raise ValueError(f"{name}: expected a bool, got {flag!r}")
        if progress_bar is not None and not isinstance(progress_bar, bool):
            raise ValueError(f"progress_bar: expected None or a bool, got {progress_bar!r}")
        self._model_mode: Literal["train", "eval"] = model_mode
        self._float32 = float32
        self._at_start = at_start
        self._progress_bar = progress_bar
        self._warned_half = False
        if not is_real(eps, 0, lo_open=True):
            raise ValueError(f"eps: expected a finite number > 0 (pixel units, e.g. 2/255), got {eps!r}")
        if alpha is not None and not is_real(alpha, 0, lo_open=True):
            raise ValueError(f"alpha: expected None or a finite number > 0, got {alpha!r}")
        if norm not in NORMS:
            raise ValueError(f"norm: expected one of {list(NORMS)}, got {norm!r}")
        if dataset is not None and not (hasattr(dataset, "__getitem__") and hasattr(dataset, "__len__")):
            raise ValueError(
                f"dataset: expected a map-style Dataset or a sequence of batch dicts, got {type(dataset).__name__}"
            )
        self._dataset = dataset
        self._eps = float(eps)
        self._alpha = None if alpha is None else float(alpha)
        self._norm = norm
        self._collate = collate_fn or default_collate
        # probe set: [(draw, index)] of the whole set, and this rank's cached batches [(batch_id, batch)]
        self._items: list[tuple[int, int]] = []
        self._restored_items: list[tuple[int, int]] | None = None  # the frame set of a checkpoint, if loaded
        self._batches: list[tuple[int, dict[str, Any]]] = []
        self._built: tuple[int, int] | None = None  # (world_size, global_rank) the shard was built for
        self._t_epoch_start: float | None = None
        self._t_last_batch: float | None = None
        self.history: list[dict[str, float]] = []
        """One dict of the logged values under their canonical ``val/probe/...`` names (plus ``step`` and
        ``epoch``) per probe run; saved in checkpoints."""
        self.last_samples: dict[str, Tensor] = {}
        """This rank's per-sample values of the last run: ``dloss_third``, ``dloss_wrist``, ``blackout_third``,
        ``blackout_wrist``, ``clean`` (CPU float64, in probe-set order of the local shard)."""

    @override
    def _state_key_arguments(self) -> dict[str, Any]:
        return dict(
            draws=self._draws,
            per_draw=self._per_draw,
            eps=self._eps,
            alpha=self._alpha,
            norm=self._norm,
            seed=self._seed,
        )

    def _logged(self, values: Mapping[str, float]) -> dict[str, float]:
        """The statistics under this instance's metric names (``history`` keeps the canonical ones)."""
        return {self.metrics_prefix + k[len(_PREFIX) :]: float(v) for k, v in values.items()}

    # ------------------------------------------------------------------------------------------ probe set
    def _source(self, trainer: L.Trainer) -> Any:
        if self._dataset is not None:
            return self._dataset
        dm = getattr(trainer, "datamodule", None)
        ds = getattr(dm, "train_dataset", None) if dm is not None else None
        if ds is None:
            raise ValueError(
                "dataset: ViewRelianceProbe(dataset=None) takes the probe frames from "
                "trainer.datamodule.train_dataset, "
                f"but the trainer has {'no datamodule' if dm is None else 'a datamodule without train_dataset'}; "
                "pass dataset=... (a training Dataset or a list of batches)"
            )
        return ds

    def _select(self, ds: Any) -> list[tuple[int, int]]:
        n = len(ds)
        if n < 1:
            raise ValueError("dataset: the probe dataset is empty")
        picker = getattr(ds, "probe_indices", None)
        if callable(picker):
            idx = picker(self._per_draw, draws=self._draws, seed=self._seed)
            draws = [list(map(int, d)) for d in idx]
            if len(draws) != self._draws or any(len(d) != self._per_draw for d in draws):
                raise ValueError(
                    f"dataset: probe_indices({self._per_draw}, draws={self._draws}, seed={self._seed}) returned draws "
                    f"of sizes {[len(d) for d in draws]}"
                )
        else:
            if n < self._per_draw:
                raise ValueError(f"per_draw: expected at most len(dataset)={n} frames per draw, got {self._per_draw}")
            draws = []
            for d in range(self._draws):
                g = torch.Generator().manual_seed(mix_seed(self._seed, 0xD7A5, d))
                draws.append(torch.randperm(n, generator=g)[: self._per_draw].tolist())
        return [(d, i) for d, draw in enumerate(draws) for i in draw]

    def _build(self, trainer: L.Trainer) -> None:
        src = self._source(trainer)
        world, rank = max(int(trainer.world_size), 1), int(trainer.global_rank)
        first = src[0] if len(src) else None
        if isinstance(first, Mapping) and isinstance(first.get("instruction"), (list, tuple)):
            # a sequence of ready batches: re-batch the pooled frames, shard them
            for j, b in enumerate(src):
                try:
                    validate_batch(b)
                except ValueError as err:
                    raise ValueError(f"dataset: batch {j} breaks the batch contract: {err}") from err
            pool = [slice_batch(b, i, i + 1) for b in src for i in range(len(b["instruction"]))]
            self._items = [(0, i) for i in range(len(pool))]
            if self._restored_items is not None and self._restored_items != self._items:
                rank_zero_warn(
                    f"ViewRelianceProbe: the checkpoint's probe set ({len(self._restored_items)} frames) differs from "
                    f"the {len(pool)} frames of the batches given as dataset; probing the given batches"
                )
            mine = [(j, pool[j]) for j in range(rank, len(pool), world)]
            samples = [s for _, s in mine]
            batches = []
            for k in range(0, len(samples), self._batch_size):
                chunk = samples[k : k + self._batch_size]
                batches.append(concat_batches(chunk))
        else:
            self._items = self._restored() if self._restored_items is not None else self._select(src)
            bad = sorted({i for _, i in self._items if not 0 <= i < len(src)})
            if bad:
                raise ValueError(
                    f"dataset: the checkpoint's probe set has frame indices {bad[:5]} outside the dataset of "
                    f"len(dataset)={len(src)} (was the run resumed on other data?)"
                )
            mine_items = self._items[rank::world]
            batches = []
            for k in range(0, len(mine_items), self._batch_size):
                chunk = [src[i] for _, i in mine_items[k : k + self._batch_size]]
                batches.append(self._collate(chunk))
        self._batches = []
        for b_id, b in enumerate(batches):
            try:
                validate_batch(b)
            except ValueError as err:
                raise ValueError(f"dataset: probe batch {b_id} breaks the batch contract: {err}") from err
            self._batches.append((b_id * world + rank, _compact_views(b)))
        self._built = (world, rank)

    def _restored(self) -> list[tuple[int, int]]:
        """The checkpoint's frame set, which a resumed run probes (with a note if this run would pick others)."""
        assert self._restored_items is not None
        items = self._restored_items
        if self._items and items != self._items:
            rank_zero_info(
                "ViewRelianceProbe: probing the checkpoint's frame set, which differs from the one this run's seed "
                "and data select"
            )
        return items

    def _ensure_built(self, trainer: L.Trainer) -> None:
        if self._built != (max(int(trainer.world_size), 1), int(trainer.global_rank)):
            self._build(trainer)

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage not in ("fit", "validate"):
            return
        check_protocol(pl_module, type(self).__name__, "action_loss")
        warn_if_metrics_collide(trainer, self)
        self._ensure_built(trainer)

    # ------------------------------------------------------------------------------------------ timing
    @override
    def on_validation_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._t_epoch_start = self._t_last_batch = time.perf_counter()

    @override
    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._t_last_batch = time.perf_counter()

    def _due(self, trainer: L.Trainer) -> bool:
        if trainer.sanity_checking:
            return False
        return trainer.state.fn != "fit" or (trainer.current_epoch + 1) % self._every_n_epochs == 0

    @override
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._at_start or trainer.global_step != 0 or any(h["step"] == 0 for h in self.history):
            return
        values = self._run(trainer, pl_module)
        self.history.append({"step": 0.0, "epoch": float(trainer.current_epoch), **values})
        # written straight to the loggers: Lightning's self.log has no step-level logging in on_train_start
        if trainer.is_global_zero:
            for logger in trainer.loggers:
                logger.log_metrics(self._logged(values), step=0)
        self._announce("at initialization (step 0)", values)

    @override
    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._due(trainer):
            return
        values = self._run(trainer, pl_module)
        loop = (self._t_last_batch or 0.0) - (self._t_epoch_start or 0.0)
        values["val/probe/cost_fraction"] = values["val/probe/seconds"] / loop if loop > 0 else float("nan")
        for k, v in self._logged(values).items():
            pl_module.log(k, v, on_step=False, on_epoch=True, sync_dist=trainer.world_size > 1, batch_size=1)
        self.history.append({"step": float(trainer.global_step), "epoch": float(trainer.current_epoch), **values})
        self._announce(
            f"step {trainer.global_step}", values, f" ({values['val/probe/cost_fraction']:.1%} of the validation loop)"
        )

    def _run(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict[str, float]:
        """Probe this rank's shard, reduce the sums over ranks and return the statistics (+ ``seconds``)."""
        self._ensure_built(trainer)
        t0 = time.perf_counter()
        show = self._progress_bar if self._progress_bar is not None else trainer.progress_bar_callback is not None
        sums = self.compute_sums(
            pl_module,
            precision_context=trainer.precision_plugin.forward_context,
            progress=bool(show) and trainer.is_global_zero,
        )
        dev = pl_module.device
        sums = sums.to(dev, torch.float64 if dev.type != "mps" else torch.float32)
        sums = trainer.strategy.reduce(sums, reduce_op="sum").double().cpu()
        values = self.statistics(sums)
        values["val/probe/seconds"] = time.perf_counter() - t0
        return values

    def _announce(self, when: str, values: Mapping[str, float], extra: str = "") -> None:
        who = "ViewRelianceProbe" if self._name is None else f"ViewRelianceProbe({self._name!r})"
        rank_zero_info(
            f"{who}: {when}: d_mean {values['val/probe/d_mean']:+.3g} "
            f"(t {values['val/probe/t_stat']:+.2f}), grad_share_third {values['val/probe/grad_share_third']:.3f}, "
            f"{values['val/probe/seconds']:.2f}s{extra}"
        )

    # ------------------------------------------------------------------------------------------ computation
    def compute_sums(
        self,
        pl_module: torch.nn.Module,
        precision_context: Callable[[], Any] | None = None,
        *,
        progress: bool = False,
    ) -> Tensor:
        """Run the probe on this rank's shard and return its reducible sums (float64, CPU).

        Args:
            pl_module: the policy (``action_loss(batch)``).
            precision_context: the trainer's ``precision_plugin.forward_context``; used when ``float32=False``
                (or when the weights are not float32), ignored otherwise.
            progress: show a tqdm bar over the batches.

        Safe to call from inside ``torch.inference_mode()``/``no_grad``; restores every submodule's train/eval
        flag, BatchNorm statistics and the global RNG state, leaves parameter ``.grad`` untouched.
        """
        g_sum = [0.0, 0.0]
        samples: dict[str, list[Tensor]] = {
            k: [] for k in ("dloss_third", "dloss_wrist", "blackout_third", "blackout_wrist", "clean")
        }
        device = pl_module.device if hasattr(pl_module, "device") else next(pl_module.parameters()).device
        per_sample = _supports_reduction(pl_module.action_loss)
        float32 = self._float32 and self._float32_weights(pl_module)
        ctx = (lambda: float32_block(device)) if float32 else (precision_context or nullcontext)
        batches = tqdm(self._batches, desc="ViewRelianceProbe", unit="batch", leave=False, disable=not progress)
        with (
            fork_rng_for(device),
            module_mode(pl_module, self._model_mode),
            torch.inference_mode(False),
            torch.enable_grad(),
            ctx(),
        ):
            for batch_id, cached in batches:
                batch = batch_to_device(cached, device, float32=float32)
                out, g_l1 = self._probe_batch(pl_module, batch, batch_id, per_sample)
                for k, v in out.items():
                    samples[k].append(v)
                g_sum[0] += g_l1[0]
                g_sum[1] += g_l1[1]
        cat = {k: torch.cat(v) if v else torch.zeros(0, dtype=torch.float64) for k, v in samples.items()}
        t, w = cat["dloss_third"], cat["dloss_wrist"]
        d = t - w
        sums = torch.zeros(_NUM_SUMS, dtype=torch.float64)
        sums[_G_T], sums[_G_W] = g_sum
        sums[_N] = t.numel()
        sums[_SUM_T], sums[_SUM_W], sums[_SUM_D], sums[_SUM_D2] = t.sum(), w.sum(), d.sum(), (d * d).sum()
        sums[_N_POS] = (d > 0).sum()
        sums[_BO_T], sums[_BO_W] = cat["blackout_third"].sum(), cat["blackout_wrist"].sum()
        sums[_CLEAN] = cat["clean"].sum()
        self.last_samples = cat
        return sums

    def _float32_weights(self, module: torch.nn.Module) -> bool:
        """Whether every floating-point parameter and buffer is float32/64 (else warn once: no float32 probe)."""
        low = sorted(
            {str(t.dtype) for t in (*module.parameters(), *module.buffers()) if t.is_floating_point()}
            - {str(d) for d in _FLOAT_DTYPES}
        )
        if low and not self._warned_half:
            rank_zero_warn(
                f"ViewRelianceProbe(float32=True): the module has {low} weights, so the probe cannot run in float32; "
                "it runs in the trainer's precision context instead (use a '*-mixed' precision to keep float32 "
                "weights)"
            )
            self._warned_half = True
        return not low

    def _probe_batch(
        self, pl_module: torch.nn.Module, batch: dict[str, Any], batch_id: int, per_sample: bool
    ) -> tuple[dict[str, Tensor], tuple[float, float]]:
        loss_seed = mix_seed(self._seed, 0x1055, batch_id)
        views = batch["views"]
        b = len(batch["instruction"])

        def losses(v: Mapping[str, Tensor]) -> Tensor:
            """Per-sample losses (B,) of the batch with views ``v``, same RNG for every call."""
            vb = replace_views(batch, v)
            if per_sample:
                torch.manual_seed(loss_seed)
                out = pl_module.action_loss(vb, reduction="none")
                if not isinstance(out, Tensor) or out.shape != (b,):
                    got = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
                    raise ValueError(
                        f"action_loss(batch, reduction='none'): expected a Tensor of shape ({b},), got {got}"
                    )
                return out
            vals = []
            for i in range(b):
                torch.manual_seed(mix_seed(loss_seed, i))
                vals.append(pl_module.action_loss(slice_batch(vb, i, i + 1)).reshape(()))
            return torch.stack(vals)

        def mean_loss(v: dict[str, Tensor]) -> Tensor:
            # in training mode a batched call would draw other dropout masks than the per-sample calls it is
            # compared with, so the attack ascends exactly the losses it is measured on
            if per_sample or self._model_mode == "train":
                return losses(v).mean()
            torch.manual_seed(loss_seed)
            return pl_module.action_loss(replace_views(batch, v))

        # clean loss and its input gradient (grad share)
        leaves = {n: views[n].detach().clone().requires_grad_(True) for n in VIEW_NAMES}
        clean_ps = losses(leaves)
        grads = torch.autograd.grad(clean_ps.float().sum(), [leaves[n] for n in VIEW_NAMES], allow_unused=True)
        g_t, g_w = (0.0 if g is None else float(g.detach().double().abs().sum()) for g in grads)
        clean = clean_ps.detach().double()
        del leaves, clean_ps, grads
        base = {n: views[n].detach() for n in VIEW_NAMES}
        out: dict[str, Tensor] = {"clean": clean.cpu()}
        for k, name in enumerate(VIEW_NAMES):
            gen = torch.Generator().manual_seed(mix_seed(self._seed, 0xA77AC, batch_id, k))
            adv = fgsm_rs(
                mean_loss, base, self._eps, alpha=self._alpha, norm=self._norm, target_views=(name,), generator=gen
            )
            with torch.no_grad():
                out[f"dloss_{name}"] = (losses(adv).detach().double() - clean).cpu()
                blk = apply_intervention(base, f"blackout_{name}")
                out[f"blackout_{name}"] = (losses(blk).detach().double() - clean).cpu()
        return out, (g_t, g_w)

    @staticmethod
    def statistics(sums: Tensor) -> dict[str, float]:
        """The logged values from the (reduced) sums returned by :meth:`compute_sums`."""
        s = [float(x) for x in sums]
        n = int(round(s[_N]))
        if n < 1:
            raise ValueError("sums: the probe set is empty on every rank")
        ps = paired_stats_from_sums(n, s[_SUM_T], s[_SUM_W], s[_SUM_D], s[_SUM_D2], s[_N_POS])
        g = s[_G_T] + s[_G_W]
        bt, bw = s[_BO_T] / n, s[_BO_W] / n
        bpos = max(bt, 0.0) + max(bw, 0.0)
        return {
            "val/probe/dloss_third": ps.mean_a,
            "val/probe/dloss_wrist": ps.mean_b,
            "val/probe/d_mean": ps.d_mean,
            "val/probe/t_stat": ps.t_stat,
            "val/probe/frac_third_gt_wrist": ps.frac_a_gt_b,
            "val/probe/grad_share_third": s[_G_T] / g if g > 0 else 0.5,
            "val/probe/blackout_dloss_third": bt,
            "val/probe/blackout_dloss_wrist": bw,
            "val/probe/blackout_share_third": max(bt, 0.0) / bpos if bpos > 0 else float("nan"),
            "val/probe/clean_loss": s[_CLEAN] / n,
        }

    # ------------------------------------------------------------------------------------------ state
    @override
    def state_dict(self) -> dict[str, Any]:
        return {"version": 1, "items": [list(i) for i in self._items], "history": [dict(h) for h in self.history]}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = [dict(h) for h in state_dict.get("history", [])]
        items = state_dict.get("items")
        if items:
            restored = [(int(d), int(i)) for d, i in items]
            self._restored_items = restored
            if restored != self._items:  # built at setup from this run's seed and data: probe the checkpoint's
                self._built = None


def probe_history(checkpoint: str | Path) -> list[dict[str, float]]:
    """The :attr:`ViewRelianceProbe.history` a Lightning checkpoint saved, e.g. to read alarm bands off an SFT run.

    The probe keeps its history in the checkpoint's ``callbacks`` entry (under its ``state_key``); the file is read
    with ``torch.load(weights_only=True)``, which runs no pickled code. Entries are in the order measured, the
    ``at_start`` probe (step 0) first when there was one.

    Args:
        checkpoint: a ``.ckpt`` saved by a Trainer that had exactly one ``ViewRelianceProbe``.

    Returns:
        One ``{"step", "epoch", "val/probe/..."}`` mapping per probe measurement.

    Raises:
        FileNotFoundError: ``checkpoint`` does not exist.
        ValueError: it holds no probe state, or several probes' (the message names the keys found).
    """
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: {str(path)!r} does not exist")
    saved = torch.load(path, map_location="cpu", weights_only=True).get("callbacks") or {}
    probes = [k for k, v in saved.items() if str(k).startswith("ViewRelianceProbe") and "history" in v]
    if len(probes) != 1:
        found = "none" if not probes else f"{len(probes)}: {probes}"
        raise ValueError(
            f"checkpoint: expected one ViewRelianceProbe state in {str(path)!r}, found {found} (callback states: "
            f"{sorted(map(str, saved))})"
        )
    return [dict(h) for h in saved[probes[0]]["history"]]


__all__ = ["PROBE_METRICS", "ViewRelianceProbe", "probe_history"]
