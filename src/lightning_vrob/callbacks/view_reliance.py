r"""View-reliance probe and collapse alarm
=======================================

:class:`ViewRelianceProbe` measures, on a fixed probe set of training frames, how much the action loss
depends on each camera view, cheaply and at every validation, so view collapse can be watched as it
emerges between expensive closed-loop evaluations. It is the paper's Appendix C protocol:

- **per-view adversarial sensitivity**: ``dloss_v = loss(x + delta_v) - loss(x)`` where ``delta_v`` is the
  Fast-AT attack (:func:`lightning_vrob.attacks.fgsm_rs`: one step, ``eps = 2/255``, step ``eps``, uniform
  random start) restricted to view ``v``; over 3 fixed draws x 128 frames it reports the means, the mean
  paired difference ``d = dloss_third - dloss_wrist``, its paired t-statistic and the fraction of frames
  with ``dloss_third > dloss_wrist``;
- **input-gradient share** of the third view, ``sum |dL/dx_third|_1 / (sum |dL/dx_third|_1 + sum |dL/dx_wrist|_1)``
  over the probe set at the clean input (the paper's "third-person share of the visual input-gradient");
- **black-out loss increase** of each view (``loss`` with one view blacked out minus clean loss) and
  ``blackout_share_third = bt+ / (bt+ + bw+)`` with ``b+ = max(b, 0)``.

:class:`CollapseAlarm` watches the probe's shares and acts (warn, stop, raise the View Swap probability)
when one view's share stays outside a band for several consecutive validations.
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch import Tensor
from torch.utils.data import Dataset, default_collate
from typing_extensions import override

from lightning_vrob.attacks import NORMS, fgsm_rs
from lightning_vrob.batch import VIEW_NAMES, replace_views, validate_batch
from lightning_vrob.callbacks._schedule import mix_seed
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
"""The probe's public metric names (DESIGN.md). It also logs ``val/probe/clean_loss``,
``val/probe/blackout_share_third``, ``val/probe/seconds`` and ``val/probe/cost_fraction``."""

# indices of the reduced sums
_N, _SUM_T, _SUM_W, _SUM_D, _SUM_D2, _N_POS, _G_T, _G_W, _BO_T, _BO_W, _CLEAN = range(11)
_NUM_SUMS = 11


def _validate_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return value


def _supports_reduction(fn: Callable[..., Any]) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return "reduction" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def _slice_batch(batch: Mapping[str, Any], i: int, j: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if k == "views":
            out[k] = {n: t[i:j] for n, t in v.items()}
        elif isinstance(v, Tensor) and v.ndim > 0:
            out[k] = v[i:j]
        elif isinstance(v, (list, tuple)):
            out[k] = list(v[i:j])
        else:
            out[k] = v
    return out


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Normal (non-inference) float copies on ``device``: safe for autograd even if made in inference mode."""
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if k == "views":
            out[k] = {n: _as_float_image(t).to(device).clone() for n, t in v.items()}
        elif isinstance(v, Tensor):
            out[k] = v.to(device).clone()
        else:
            out[k] = v
    return out


def _as_float_image(t: Tensor) -> Tensor:
    return t.float().div_(255.0) if t.dtype == torch.uint8 else t.float()


def _compact_views(batch: dict[str, Any]) -> dict[str, Any]:
    """Store views as uint8 when that is lossless (frames decoded from 8-bit images), to keep the cache small."""
    views = {}
    for n, t in batch["views"].items():
        q = (t * 255.0).round()
        views[n] = q.to(torch.uint8) if torch.equal(q / 255.0, t) else t
    return replace_views(batch, views)


class ViewRelianceProbe(Callback):
    r"""Per-view sensitivity, input-gradient share and black-out loss on a fixed probe set, every validation.

    The probe set is fixed at ``setup``: ``draws`` independent draws of ``per_draw`` frames (paper: 3 x 128
    mid-episode frames, stratified across suites) from ``dataset``, or from ``trainer.datamodule.train_dataset``
    when ``dataset`` is None. If that dataset has a ``probe_indices(per_draw, draws=draws, seed=seed)`` method it
    picks the frames (:class:`~lightning_vrob.data.dataset.MultiViewChunkDataset` takes mid-episode frames,
    stratified round-robin over tasks); otherwise each draw is a uniform sample without replacement. The frames are loaded once and kept on the CPU (as uint8 when that
    is lossless: ``2 * 3 * H * W`` bytes per frame, 115 MB for 384 frames at 224 px).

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
    attack always uses the batched mean loss: with the module in eval mode samples do not interact, and
    the sign (l_inf) or per-sample normalised (l2) step of a mean equals that of each sample's own loss.
    Every loss evaluation of a batch re-seeds the global RNG with the same seed (inside
    ``torch.random.fork_rng``), so stochastic losses (flow matching noise and times) compare like with like
    and the training RNG stream is left exactly as it was. The probe runs under
    ``torch.inference_mode(False)`` and ``torch.enable_grad()`` on clones of the cached frames (Lightning's
    validation runs in inference mode), inside the trainer's precision context, in eval mode; it restores
    the module's train/eval mode and never touches parameter ``.grad`` (gradients are taken with
    ``torch.autograd.grad`` w.r.t. the inputs only, and the unwrapped module is called, so no DDP hook fires).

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

    Raises:
        ValueError: an argument is out of range (the message names it and its value), or at ``setup`` the
            probe set cannot be built (no dataset, too few frames, samples breaking the batch contract).
        AttributeError: at ``setup``, the LightningModule has no ``action_loss``.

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
    ) -> None:
        super().__init__()
        self._draws = _validate_int("draws", draws, 1)
        self._per_draw = _validate_int("per_draw", per_draw, 1)
        self._batch_size = _validate_int("batch_size", batch_size, 1)
        self._every_n_epochs = _validate_int("every_n_epochs", every_n_epochs, 1)
        self._seed = _validate_int("seed", seed, 0)
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not math.isfinite(eps) or eps <= 0:
            raise ValueError(f"eps: expected a finite number > 0 (pixel units, e.g. 2/255), got {eps!r}")
        if alpha is not None and (
            isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not math.isfinite(alpha) or alpha <= 0
        ):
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
        self._batches: list[tuple[int, dict[str, Any]]] = []
        self._built: tuple[int, int] | None = None  # (world_size, global_rank) the shard was built for
        self._t_epoch_start: float | None = None
        self._t_last_batch: float | None = None
        self.history: list[dict[str, float]] = []
        """One dict of the logged values (plus ``step`` and ``epoch``) per probe run; saved in checkpoints."""
        self.last_samples: dict[str, Tensor] = {}
        """This rank's per-sample values of the last run: ``dloss_third``, ``dloss_wrist``, ``blackout_third``,
        ``blackout_wrist``, ``clean`` (CPU float64, in probe-set order of the local shard)."""

    @property
    def state_key(self) -> str:
        return self._generate_state_key(draws=self._draws, per_draw=self._per_draw, eps=self._eps, seed=self._seed)

    # ------------------------------------------------------------------------------------------ probe set
    def _source(self, trainer: L.Trainer) -> Any:
        if self._dataset is not None:
            return self._dataset
        dm = getattr(trainer, "datamodule", None)
        ds = getattr(dm, "train_dataset", None) if dm is not None else None
        if ds is None:
            raise ValueError(
                "dataset: ViewRelianceProbe(dataset=None) takes the probe frames from trainer.datamodule.train_dataset, "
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
                    f"dataset: probe_indices({self._per_draw}, draws={self._draws}, seed={self._seed}) returned draws of "
                    f"sizes {[len(d) for d in draws]}"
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
            pool = [_slice_batch(b, i, i + 1) for b in src for i in range(len(b["instruction"]))]
            self._items = [(0, i) for i in range(len(pool))]
            mine = [(j, pool[j]) for j in range(rank, len(pool), world)]
            samples = [s for _, s in mine]
            batches = []
            for k in range(0, len(samples), self._batch_size):
                chunk = samples[k : k + self._batch_size]
                batches.append(_concat(chunk))
        else:
            self._items = self._select(src)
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

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage not in ("fit", "validate"):
            return
        if not callable(getattr(pl_module, "action_loss", None)):
            raise AttributeError(
                f"{type(pl_module).__name__} has no action_loss(batch): ViewRelianceProbe needs the policy protocol "
                "(action_loss(batch) -> scalar, differentiable w.r.t. batch['views'])"
            )
        if self._built != (max(int(trainer.world_size), 1), int(trainer.global_rank)):
            self._build(trainer)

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
    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._due(trainer):
            return
        if self._built != (max(int(trainer.world_size), 1), int(trainer.global_rank)):
            self._build(trainer)
        t0 = time.perf_counter()
        sums = self.compute_sums(pl_module, precision_context=trainer.precision_plugin.forward_context)
        dev = pl_module.device
        sums = sums.to(dev, torch.float64 if dev.type != "mps" else torch.float32)
        sums = trainer.strategy.reduce(sums, reduce_op="sum").double().cpu()
        elapsed = time.perf_counter() - t0
        values = self.statistics(sums)
        loop = (self._t_last_batch or t0) - (self._t_epoch_start or t0)
        values["val/probe/seconds"] = elapsed
        values["val/probe/cost_fraction"] = elapsed / loop if loop > 0 else float("nan")
        for k, v in values.items():
            pl_module.log(k, float(v), on_step=False, on_epoch=True, sync_dist=trainer.world_size > 1, batch_size=1)
        self.history.append({"step": float(trainer.global_step), "epoch": float(trainer.current_epoch), **values})
        rank_zero_info(
            f"ViewRelianceProbe: step {trainer.global_step}: d_mean {values['val/probe/d_mean']:+.3g} "
            f"(t {values['val/probe/t_stat']:+.2f}), grad_share_third {values['val/probe/grad_share_third']:.3f}, "
            f"{elapsed:.2f}s ({values['val/probe/cost_fraction']:.1%} of the validation loop)"
        )

    # ------------------------------------------------------------------------------------------ computation
    def compute_sums(self, pl_module: torch.nn.Module, precision_context: Callable[[], Any] | None = None) -> Tensor:
        """Run the probe on this rank's shard and return its reducible sums (float64, CPU).

        Safe to call from inside ``torch.inference_mode()``/``no_grad``; restores train/eval mode and the
        global RNG state, leaves parameter ``.grad`` untouched.
        """
        g_sum = [0.0, 0.0]
        samples: dict[str, list[Tensor]] = {
            k: [] for k in ("dloss_third", "dloss_wrist", "blackout_third", "blackout_wrist", "clean")
        }
        device = pl_module.device if hasattr(pl_module, "device") else next(pl_module.parameters()).device
        per_sample = _supports_reduction(pl_module.action_loss)
        was_training = pl_module.training
        ctx = precision_context or nullcontext
        rng_devices = [device.index or 0] if device.type == "cuda" else []
        try:
            pl_module.eval()
            with torch.random.fork_rng(devices=rng_devices), torch.inference_mode(False), torch.enable_grad(), ctx():
                for batch_id, cached in self._batches:
                    batch = _to_device(cached, device)
                    out, g_l1 = self._probe_batch(pl_module, batch, batch_id, per_sample)
                    for k, v in out.items():
                        samples[k].append(v)
                    g_sum[0] += g_l1[0]
                    g_sum[1] += g_l1[1]
        finally:
            pl_module.train(was_training)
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
                vals.append(pl_module.action_loss(_slice_batch(vb, i, i + 1)).reshape(()))
            return torch.stack(vals)

        def mean_loss(v: dict[str, Tensor]) -> Tensor:
            if per_sample:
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
        return {"items": list(self._items), "history": [dict(h) for h in self.history]}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = [dict(h) for h in state_dict.get("history", [])]
        items = state_dict.get("items")
        if items and self._items and [tuple(i) for i in items] != self._items:
            rank_zero_warn(
                "ViewRelianceProbe: the checkpoint's probe set differs from this run's (same seed and data?)"
            )


def _concat(samples: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in samples[0].items():
        if k == "views":
            out[k] = {n: torch.cat([s["views"][n] for s in samples]) for n in v}
        elif isinstance(v, Tensor):
            out[k] = torch.cat([s[k] for s in samples])
        elif isinstance(v, list):
            out[k] = [x for s in samples for x in s[k]]
        else:
            out[k] = v
    return out


# ================================================================================================ alarm
_DIRECTIONS = ("wrist", "third")


class CollapseAlarm(Callback):
    r"""Warn (and optionally stop training or raise the View Swap probability) when view collapse sets in.

    The signal is a third-view *share* read from ``trainer.callback_metrics`` after each validation; by
    default both shares the :class:`ViewRelianceProbe` logs:

    - ``val/probe/grad_share_third``: the third view's part of the clean loss' input-gradient L1 mass;
    - ``val/probe/blackout_share_third``: the third view's part of the (positive) black-out loss increase.

    A share below ``low`` means the loss barely depends on the third view (**wrist-dominant**), above ``high``
    that it barely depends on the wrist view (**third-dominant**). A validation is *collapsed* when any
    (``require="any"``) or every (``require="all"``) monitored share is out of band in the same direction; monitors that are missing or not
    finite (``blackout_share_third`` is nan when no black-out raises the loss) are left out of the decision.
    After ``patience`` consecutive collapsed validations in one direction the alarm fires once: a warning
    naming the values, then the ``action``; the count then restarts, so a persisting collapse fires again
    after another ``patience`` validations. Validations where no monitored metric is available are
    skipped (they neither count nor reset).

    Why these defaults: the paper's gradient analysis (Appendix C) finds a third-view share of 0.435 while
    the policy still uses both views and 0.146 once it has become wrist-dominant; a share outside
    ``[0.2, 0.8]`` means one view carries more than four times the other's gradient mass. ``patience=3``
    asks for the imbalance to persist over three validations, because the share is noisy early in training
    (the paper's per-view sensitivity flips sign within the first 1k steps).

    Args:
        monitors: metric names of third-view shares in ``[0, 1]``.
        low: lower edge of the healthy band (share below: wrist-dominant).
        high: upper edge of the healthy band (share above: third-dominant).
        patience: consecutive collapsed validations before firing (the paper's "M").
        require: ``"any"`` or ``"all"`` monitored shares out of band.
        action: ``"warn"`` (only warn), ``"stop"`` (warn, then ``trainer.should_stop = True``, decided
            jointly over ranks) or ``"swap"`` (warn, then raise the probability of the trainer's
            :class:`~lightning_vrob.callbacks.view_swap.ViewSwapCallback` by ``swap_increment``, capped at
            ``max_swap_prob``).
        swap_increment: how much ``action="swap"`` raises the View Swap probability per firing.
        max_swap_prob: cap of the View Swap probability.

    Raises:
        ValueError: an argument is out of range (the message names it and its value); at ``setup`` with
            ``action="swap"``, the trainer has no View Swap callback.

    Example:
        >>> from types import SimpleNamespace
        >>> alarm = CollapseAlarm(monitors=("val/probe/grad_share_third",), patience=2)
        >>> trainer = SimpleNamespace(callback_metrics={"val/probe/grad_share_third": 0.1}, sanity_checking=False,
        ...                           global_step=0, should_stop=False, callbacks=[], loggers=[])
        >>> [alarm.update(trainer) for _ in range(3)]
        [None, 'wrist', None]
        >>> alarm.fired
        [{'step': 0, 'direction': 'wrist', 'values': {'val/probe/grad_share_third': 0.1}}]
    """

    def __init__(
        self,
        monitors: Sequence[str] = ("val/probe/grad_share_third", "val/probe/blackout_share_third"),
        low: float = 0.2,
        high: float = 0.8,
        patience: int = 3,
        require: Literal["any", "all"] = "any",
        action: Literal["warn", "stop", "swap"] = "warn",
        swap_increment: float = 0.25,
        max_swap_prob: float = 0.5,
    ) -> None:
        super().__init__()
        if isinstance(monitors, str) or not monitors or not all(isinstance(m, str) and m for m in monitors):
            raise ValueError(f"monitors: expected a non-empty sequence of metric names, got {monitors!r}")
        for name, v in (
            ("low", low),
            ("high", high),
            ("swap_increment", swap_increment),
            ("max_swap_prob", max_swap_prob),
        ):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{name}: expected a number in [0, 1], got {v!r}")
        if not low < high:
            raise ValueError(f"low, high: expected low < high, got low={low!r}, high={high!r}")
        self._patience = _validate_int("patience", patience, 1)
        if require not in ("any", "all"):
            raise ValueError(f"require: expected 'any' or 'all', got {require!r}")
        if action not in ("warn", "stop", "swap"):
            raise ValueError(f"action: expected 'warn', 'stop' or 'swap', got {action!r}")
        if action == "swap" and swap_increment <= 0:
            raise ValueError(f"swap_increment: expected > 0 with action='swap', got {swap_increment!r}")
        self._monitors = tuple(monitors)
        self._low, self._high = float(low), float(high)
        self._require = require
        self._action = action
        self._swap_increment = float(swap_increment)
        self._max_swap_prob = float(max_swap_prob)
        self._count = 0
        self._direction: str | None = None
        self._missing_warned = False
        self._schedules: dict[str, tuple[float, float]] = {}  # schedules set by action="swap", re-applied on resume
        self.fired: list[dict[str, Any]] = []
        """One entry per firing: ``step``, ``direction`` (``"wrist"`` or ``"third"`` dominant) and the values."""
        self.history: list[dict[str, Any]] = []
        """One entry per counted validation: ``step``, ``direction`` (None if healthy), ``count``."""

    @property
    def state_key(self) -> str:
        return self._generate_state_key(monitors=self._monitors, low=self._low, high=self._high)

    @property
    def consecutive(self) -> int:
        """Current number of consecutive collapsed validations in :attr:`direction`."""
        return self._count

    @property
    def direction(self) -> str | None:
        """Direction of the current streak: ``"wrist"`` (wrist-dominant), ``"third"`` or None."""
        return self._direction

    def classify(self, values: Mapping[str, float]) -> str | None:
        """Collapse direction of one validation's shares: ``"wrist"``, ``"third"`` or None (healthy/mixed)."""
        flags = [("wrist" if v < self._low else "third" if v > self._high else None) for v in values.values()]
        if self._require == "all":
            return flags[0] if flags and flags[0] is not None and all(f == flags[0] for f in flags) else None
        seen = {f for f in flags if f is not None}
        return seen.pop() if len(seen) == 1 else None

    def _swap_callbacks(self, trainer: Any) -> list[Any]:
        return [cb for cb in getattr(trainer, "callbacks", []) if type(cb).__name__ == "ViewSwapCallback"]

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self._action == "swap" and stage == "fit" and not self._swap_callbacks(trainer):
            raise ValueError(
                "action: CollapseAlarm(action='swap') raises the View Swap probability, but the trainer has no "
                "ViewSwapCallback; add one (it may start at prob=0) or use action='warn'/'stop'"
            )

    def update(self, trainer: Any) -> str | None:
        """Read the monitored metrics, update the streak and fire if due; returns the direction when it fires."""
        metrics = trainer.callback_metrics
        values: dict[str, float] = {}
        for m in self._monitors:
            v = metrics.get(m)
            v = float(v) if v is not None else float("nan")
            if math.isfinite(v):
                values[m] = v
            elif not self._missing_warned:
                rank_zero_warn(
                    f"CollapseAlarm: metric {m!r} is missing or not finite at step {trainer.global_step}; it is left "
                    "out of this validation's decision (is ViewRelianceProbe among the callbacks? "
                    "blackout_share_third is nan when no black-out raises the loss). Available: "
                    f"{sorted(k for k in metrics if k.startswith('val/'))} (warned once)"
                )
                self._missing_warned = True
        if not values:
            return None
        direction = self.classify(values)
        if direction is None:
            self._count, self._direction = 0, None
        elif direction == self._direction:
            self._count += 1
        else:
            self._count, self._direction = 1, direction
        self.history.append({"step": int(trainer.global_step), "direction": direction, "count": self._count})
        for logger in getattr(trainer, "loggers", []):
            logger.log_metrics({"val/alarm/consecutive": float(self._count)}, step=int(trainer.global_step))
        if self._count < self._patience:
            return None
        assert self._direction is not None
        fired = self._direction
        self._count = 0
        self.fired.append({"step": int(trainer.global_step), "direction": fired, "values": values})
        shown = ", ".join(f"{k}={v:.3f}" for k, v in values.items())
        rank_zero_warn(
            f"CollapseAlarm: {fired}-dominant view collapse for {self._patience} consecutive validations at step "
            f"{trainer.global_step} ({shown}; healthy band [{self._low}, {self._high}]); action={self._action!r}"
        )
        if self._action == "stop":
            trainer.should_stop = True
        elif self._action == "swap":
            for old, new in raise_swap_probability(trainer, self._swap_increment, self._max_swap_prob):
                rank_zero_warn(f"CollapseAlarm: ViewSwapCallback probability {old:.3f} -> {new:.3f}")
            self._schedules = _schedules(trainer)
        return fired

    @override
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._schedules:
            return
        from lightning_vrob.callbacks._schedule import StepSchedule

        counts: dict[str, int] = {}
        for cb in trainer.callbacks:
            name = type(cb).__name__
            if name in ("ViewSwapCallback", "FastATCallback") and hasattr(cb, "schedule"):
                k = counts.get(name, 0)
                counts[name] = k + 1
                if f"{name}:{k}" in self._schedules:
                    prob, offset = self._schedules[f"{name}:{k}"]
                    cb.schedule = StepSchedule(prob, offset, cb.schedule.seed)

    @override
    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        self.update(trainer)
        if self._action == "stop" and trainer.world_size > 1:
            trainer.should_stop = trainer.strategy.reduce_boolean_decision(bool(trainer.should_stop), all=False)

    @override
    def state_dict(self) -> dict[str, Any]:
        return {
            "count": self._count,
            "direction": self._direction,
            "fired": [dict(f) for f in self.fired],
            "history": [dict(h) for h in self.history],
            "schedules": {k: list(v) for k, v in self._schedules.items()},
        }

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._count = int(state_dict.get("count", 0))
        self._direction = state_dict.get("direction")
        self.fired = [dict(f) for f in state_dict.get("fired", [])]
        self.history = [dict(h) for h in state_dict.get("history", [])]
        self._schedules = {k: (float(v[0]), float(v[1])) for k, v in state_dict.get("schedules", {}).items()}


def _shrink_window(prob: float, offset: float, lo: float, hi: float) -> tuple[float, float]:
    """The part of the window ``[offset, offset + prob)`` outside ``[lo, hi)`` (the larger side if split)."""
    below = max(0.0, min(offset + prob, lo) - offset)
    above_start = max(offset, hi)
    above = max(0.0, offset + prob - above_start)
    if below >= above:
        return below, offset
    return above, above_start


def raise_swap_probability(trainer: Any, increment: float, max_prob: float = 1.0) -> list[tuple[float, float]]:
    """Raise the step probability of every ``ViewSwapCallback`` of ``trainer`` by ``increment`` (capped).

    The swap window ``[offset, offset + prob)`` of the shared step schedule grows upwards when it fits in
    ``[0, 1)`` and downwards otherwise; the windows of ``FastATCallback`` instances with the same schedule
    seed give up the steps the swap takes, so AT and swap stay mutually exclusive and the paper's
    SFT->AT+Swap split (AT ``[0, 0.75)``, swap ``[0.75, 1)``) becomes e.g. AT ``[0, 0.5)``, swap ``[0.5, 1)``.

    Returns:
        ``(old, new)`` probability per View Swap callback.
    """
    from lightning_vrob.callbacks._schedule import StepSchedule

    changes = []
    callbacks = list(getattr(trainer, "callbacks", []))
    for cb in callbacks:
        if type(cb).__name__ != "ViewSwapCallback":
            continue
        sch = cb.schedule
        new_prob = min(sch.prob + increment, max_prob)
        offset = sch.offset if sch.offset + new_prob <= 1.0 else 1.0 - new_prob
        cb.schedule = StepSchedule(new_prob, offset, sch.seed)
        for other in callbacks:
            if type(other).__name__ == "FastATCallback" and other.schedule.seed == sch.seed:
                o = other.schedule
                prob, off = _shrink_window(o.prob, o.offset, offset, offset + new_prob)
                other.schedule = StepSchedule(prob, min(off, 1.0 - prob), o.seed)
        changes.append((sch.prob, new_prob))
    return changes


def _schedules(trainer: Any) -> dict[str, tuple[float, float]]:
    """``{"<ClassName>:<k>": (prob, offset)}`` of the step-scheduled callbacks (for the alarm's state)."""
    out: dict[str, tuple[float, float]] = {}
    counts: dict[str, int] = {}
    for cb in getattr(trainer, "callbacks", []):
        name = type(cb).__name__
        if name in ("ViewSwapCallback", "FastATCallback") and hasattr(cb, "schedule"):
            k = counts.get(name, 0)
            counts[name] = k + 1
            out[f"{name}:{k}"] = (float(cb.schedule.prob), float(cb.schedule.offset))
    return out
