r"""
Fast adversarial training
=========================

:class:`FastATCallback` replaces the camera views of a training batch by FGSM-with-random-start (Fast-AT,
Wong et al. 2020) or PGD-k perturbations before ``training_step`` sees them, as in the paper's Direct AT,
SFT->AT and SFT->AT+Swap recipes (``l_inf``, ``eps = 1/255``, step ``eps``, uniform random start, both views
jointly, ``eps`` ramped from 0 over the first 500 optimiser steps).

How it works, and why it is safe:

- The batch dict is edited in ``on_train_batch_start`` (``batch["views"] = adversarial views``); Lightning
  passes the same dict to ``training_step``, so the module trains on the perturbed input and needs no change
  beyond the protocol method ``action_loss(batch) -> Tensor``.
- The attack forward runs inside ``trainer.precision_plugin.forward_context()``: the same autocast as the
  training step (e.g. ``bf16-mixed``). Under float16 autocast the loss is multiplied by the GradScaler's scale
  before differentiation (the step direction is scale-invariant) to avoid underflow.
- Gradients come from ``torch.autograd.grad`` w.r.t. the perturbation only: parameter ``.grad`` is untouched,
  so nothing leaks into gradients accumulated over micro-batches (a plain ``loss.backward()`` would leak,
  because Lightning zeroes gradients only at the start of an accumulation window). Weight gradients are not
  even computed, only the input gradient.
- ``pl_module`` in a callback hook is the unwrapped LightningModule, so the attack forward does not go through
  the DDP wrapper, and because no parameter receives a gradient, no DDP reducer hook fires: there is no
  gradient synchronisation to suppress and ``no_sync`` is not needed (nor would it help: it only defers the
  all-reduce of a backward that does go through the wrapper). Sharded strategies (FSDP, DeepSpeed, model
  parallel) need the forward to go through the wrapper and are rejected in ``setup``.
- The global RNG state (CPU and the views' CUDA device) is forked around the attack, so dropout masks or
  flow-matching noise of the training step are the ones a clean run would draw: after the step, parameter
  gradients equal those of a clean run on the perturbed input, bit for bit on CPU float32.
- By default the attack runs in the module's current (training) mode, as Fast-AT does; BatchNorm running
  statistics updated by the attack forward are restored afterwards. ``model_mode="eval"`` switches to eval for
  the attack and restores every submodule's own mode.
- Randomness is a pure function of ``(seed, global rank, micro-batch counter)`` and the on/off decision of a
  step of ``(schedule_seed, trainer.global_step)`` (see :mod:`lightning_vrob.callbacks._schedule`): random
  starts differ across DDP ranks, all ranks attack on the same steps, and a resumed run reproduces the
  perturbations of an uninterrupted one (the counter is in ``state_dict``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor
from typing_extensions import override

from lightning_vrob._checks import is_real
from lightning_vrob.attacks import NORMS, get_attack, perturbation_norms, pgd, resolve_eps
from lightning_vrob.batch import replace_views, validate_view
from lightning_vrob.callbacks._common import (
    ScheduledCallback,
    check_protocol,
    check_strategy,
    fork_rng_for,
    loss_of,
    module_mode,
    resolve_view_choice,
    seeded_generator,
    should_log,
    views_of,
    warn_if_metrics_collide,
)
from lightning_vrob.callbacks._schedule import validate_int
from lightning_vrob.conditions import VIEW_NAMES

_STREAM_ATTACK = 0xA77AC
_STREAM_GUARD = 0x6A4D


def l2_diameter(shape: tuple[int, ...]) -> float:
    """The l2 diameter ``sqrt(C * H * W)`` of the ``[0, 1]`` cube of one image of shape ``(C, H, W)``: no l2
    perturbation of a valid image can be longer (about 388 for 3 x 224 x 224).

    Example:
        >>> round(l2_diameter((3, 224, 224)), 2)
        387.98
    """
    return math.sqrt(math.prod(shape))


class FastATCallback(ScheduledCallback):
    r"""Fast adversarial training (FGSM with random start, or PGD-k) on the camera views.

    On each adversarial step the views of the batch are replaced by ``clip(x + delta)`` where ``delta`` starts
    at ``U(-eps, eps)`` per pixel (``l_inf``; for ``l2`` a random direction scaled to a radius ``U(0, eps)``
    per sample and view), takes ``steps`` steps of size ``alpha`` along ``sign(grad)`` (``l_inf``) or
    ``grad / ||grad||_2`` per sample and view (``l2``), each projected onto the view's ``eps``-ball and
    clamped to ``[0, 1]``. See the module docstring for the mechanics (autocast, accumulation, DDP, RNG).

    Logged on the steps the trainer writes to its loggers (``Trainer(log_every_n_steps=...)``; nothing is
    computed for the metrics on the other steps): ``train/at/active``, ``train/at/eps`` (the ramped budget; per
    view as ``train/at/eps/<view>`` when budgets differ), ``train/at/adv_loss`` (the training loss on the
    perturbed batch, free), ``train/at/delta_linf/<view>`` and ``train/at/delta_l2/<view>`` (max and mean
    per-sample norm of the applied perturbation), and ``train/at/clean_loss`` if ``log_clean_loss`` (one extra
    forward on those steps). The guard writes ``train/at/guard_{clean,fgsm,pgd}_loss``, ``train/at/guard_gap``
    (= PGD - FGSM loss) and ``train/at/guard_efficiency`` (= (FGSM - clean) / (PGD - clean)) directly to the
    loggers at its own steps.

    Args:
        eps: perturbation budget in pixel units (default ``1/255``); a real number (``float``, ``int``, numpy scalar
            or 0-d tensor) for every attacked view or a per-view dict (e.g. ``{"third": 2/255, "wrist": 1/255}``).
            Under ``l_inf`` it bounds each pixel, in ``[0, 1]``; under ``l2`` it bounds the norm of a view's whole
            perturbation, ``>= 0`` and at most the l2 diameter ``sqrt(3 * H * W)`` of the ``[0, 1]`` image cube (388
            at 224 px; checked at the first batch of each view size, since no valid image can be moved further),
            e.g. the paper's l2 ablation ``eps = 2``.
        alpha: step size at the full budget (``None``: ``eps`` for one step, ``2.5 * eps / steps`` for PGD);
            ramped together with ``eps``.
        steps: 1 = Fast-AT (FGSM-RS); ``k > 1`` = PGD-k with the same projection.
        norm: ``"linf"`` or ``"l2"``.
        views: ``"both"`` (joint perturbation of the two streams with independent per-view budgets, the paper),
            ``"third"`` or ``"wrist"`` (the other view is passed through bit-identical).
        prob: fraction of optimiser steps that are adversarial (1.0; the AT+Swap recipe uses 0.75).
        ramp_steps: ``eps`` grows linearly from 0 to its target over this many optimiser steps
            (``trainer.global_step``); 0 disables the ramp.
        seed: seed of the random starts (offset by the global rank, so ranks differ).
        schedule_seed: seed of the step schedule; share it with a
            :class:`~lightning_vrob.callbacks.view_swap.ViewSwapCallback` to make them exclusive per step.
        schedule_offset: the step is adversarial when ``u(schedule_seed, step)`` is in
            ``[schedule_offset, schedule_offset + prob)``.
        model_mode: ``"train"`` (attack in the current mode, BatchNorm statistics restored) or ``"eval"``.
        log_clean_loss: also compute and log the clean loss (one extra forward without gradient, on logging
            steps only).
        guard_every_n_steps: every N optimiser steps (at the first adversarial step from each multiple of N on),
            run a PGD-``guard_steps`` check on the current batch (catastrophic-overfitting guard); ``None``
            disables it.
        guard_steps: PGD steps of the guard check.
        guard_ratio: warn when FGSM reaches less than this fraction of the PGD loss increase over the clean
            loss (catastrophic overfitting: the single step no longer finds the adversarial direction).
        name: tells several instances in one Trainer apart: their metrics are logged as ``train/at/<name>/...``
            (None: ``train/at/...``) and their state is saved under their own key.
        attack: the name of the attack that makes the perturbation (:func:`lightning_vrob.attacks.register_attack`);
            ``"pgd"`` (:func:`~lightning_vrob.attacks.pgd` from a random start: FGSM-RS for ``steps=1``) is built in.
            It is called as ``attack(loss_fn, views, eps, steps, alpha=..., norm=..., target_views=...,
            generator=..., loss_scale=...)`` (:class:`~lightning_vrob.attacks.Attack`); the guard always uses PGD.

    Raises:
        ValueError: an argument is invalid (the message names the argument and the value); at the first batch of
            a view size, an ``l2`` budget larger than that view's l2 diameter.
        MisconfigurationException: in ``setup``, if the module has no ``action_loss`` or the strategy shards
            the model; during training, if a batch is not a dict with ``batch["views"]``.
        BatchContractError: on a step it attacks, an attacked view that is not a float tensor (B, 3, H, W) of
            finite values in ``[0, 1]`` (:func:`~lightning_vrob.batch.validate_view`: e.g. uint8 or 0-255 frames,
            which the attack would otherwise clamp into ``[0, 1]``).

    About the guard: catastrophic overfitting (Wong et al. 2020) is the state where the single FGSM step stops
    increasing the loss while a multi-step attack still does, i.e. the FGSM loss falls far *below* the PGD
    loss. The guard therefore warns when ``guard_efficiency < guard_ratio`` (only if PGD raises the loss at
    all); an FGSM loss slightly above the PGD loss is normal noise (e.g. under bf16) and is only logged.

    Example::

        from lightning import Trainer
        from lightning_vrob.callbacks.fast_at import FastATCallback
        from lightning_vrob.callbacks.view_swap import ViewSwapCallback

        # Direct AT / SFT->AT: l_inf 1/255, step 1/255, both views, ramp over 500 steps
        trainer = Trainer(callbacks=[FastATCallback()])
        # SFT->AT+Swap: AT on 75% of the optimiser steps, View Swap on the other 25%
        trainer = Trainer(callbacks=[FastATCallback(prob=0.75),
                                     ViewSwapCallback(prob=0.25, schedule_offset=0.75)])

    >>> cb = FastATCallback(eps=2 / 255, views="third", ramp_steps=0)
    >>> cb.target_views, round(cb.eps_at(0)["third"] * 255, 6)
    (('third',), 2.0)
    >>> FastATCallback(norm="l1")
    Traceback (most recent call last):
    ...
    ValueError: norm: expected one of ['linf', 'l2'], got 'l1'
    >>> FastATCallback(eps=2.0)
    Traceback (most recent call last):
    ...
    ValueError: eps: expected a budget in [0, 1] pixel units (1/255 = one grey level) for norm='linf', got 2.0
    >>> FastATCallback(eps=2.0, norm="l2").eps_at(500)
    {'third': 2.0, 'wrist': 2.0}

    Several instances may share a Trainer (e.g. a third-only and a wrist-only attack with their own budgets):
    each one's checkpoint state is stored under a :attr:`state_key` built from the arguments that tell them
    apart.
    """

    metrics_root = "train/at"

    def __init__(
        self,
        eps: float | Mapping[str, float] = 1 / 255,
        *,
        alpha: float | Mapping[str, float] | None = None,
        steps: int = 1,
        norm: Literal["linf", "l2"] = "linf",
        views: Literal["both", "third", "wrist"] = "both",
        prob: float = 1.0,
        ramp_steps: int = 500,
        seed: int = 0,
        schedule_seed: int = 0,
        schedule_offset: float = 0.0,
        model_mode: Literal["train", "eval"] = "train",
        log_clean_loss: bool = False,
        guard_every_n_steps: int | None = None,
        guard_steps: int = 10,
        guard_ratio: float = 0.5,
        name: str | None = None,
        attack: str = "pgd",
    ) -> None:
        super().__init__(name)
        self._attack = get_attack(attack)  # raises naming ``attack`` and the registered names
        self.attack = attack
        if norm not in NORMS:
            raise ValueError(f"norm: expected one of {list(NORMS)}, got {norm!r}")
        self.target_views = resolve_view_choice(views)
        if isinstance(eps, Mapping):
            unknown = sorted(set(eps) - set(VIEW_NAMES))
            if unknown:
                raise ValueError(f"eps: unknown view(s) {unknown} in {dict(eps)!r}; views are {list(VIEW_NAMES)}")
        self._eps = resolve_eps(eps, self.target_views)  # finite and >= 0, for every norm
        if norm == "linf" and max(self._eps.values()) > 1.0:
            raise ValueError(
                f"eps: expected a budget in [0, 1] pixel units (1/255 = one grey level) for norm='linf', got {eps!r}"
            )
        self._alpha: dict[str, float] | None = None
        if alpha is not None:
            try:
                self._alpha = resolve_eps(alpha, self.target_views)
            except ValueError as err:
                raise ValueError(str(err).replace("eps:", "alpha:", 1) + f" (alpha={alpha!r})") from None
            if min(self._alpha.values()) <= 0:
                raise ValueError(f"alpha: expected a step size > 0, got {alpha!r}")
        self.steps = validate_int("steps", steps, minimum=1)
        self.norm = norm
        self.views = views
        self.ramp_steps = validate_int("ramp_steps", ramp_steps, minimum=0)
        self._set_schedule(prob, schedule_offset, schedule_seed, seed)
        if model_mode not in ("train", "eval"):
            raise ValueError(f"model_mode: expected 'train' or 'eval', got {model_mode!r}")
        self.model_mode: Literal["train", "eval"] = model_mode
        if not isinstance(log_clean_loss, bool):
            raise ValueError(f"log_clean_loss: expected a bool, got {log_clean_loss!r}")
        self.log_clean_loss = log_clean_loss
        if guard_every_n_steps is not None:
            validate_int("guard_every_n_steps", guard_every_n_steps, minimum=1)
        self.guard_every_n_steps = guard_every_n_steps
        self.guard_steps = validate_int("guard_steps", guard_steps, minimum=1)
        if not is_real(guard_ratio, 0, 1):
            raise ValueError(f"guard_ratio: expected a number in [0, 1], got {guard_ratio!r}")
        self.guard_ratio = float(guard_ratio)

        self._generators: dict[torch.device, torch.Generator] = {}
        self._active_batch = False
        self._log_now = True
        self._guard_next_step = 0
        self._checked_shapes: set[tuple[str, tuple[int, ...]]] = set()  # (view, (C, H, W)) with a checked l2 budget
        self.last_guard: dict[str, float] | None = None  # the latest guard measurements (for inspection)

    @override
    def _state_key_arguments(self) -> dict[str, Any]:
        return dict(
            views=self.views,
            norm=self.norm,
            eps=self._eps,
            steps=self.steps,
            prob=self._init_schedule.prob,
            schedule_offset=self._init_schedule.offset,
            seed=self._init_seed,
            attack=self.attack,
        )

    # ------------------------------------------------------------------------------------------- public

    def eps_at(self, step: int) -> dict[str, float]:
        """The per-view budget at optimiser step ``step`` (after the linear ramp)."""
        f = 1.0 if self.ramp_steps == 0 else min(1.0, max(step, 0) / self.ramp_steps)
        return {v: e * f for v, e in self._eps.items()}

    def alpha_at(self, step: int) -> dict[str, float]:
        """The per-view step size at optimiser step ``step`` (ramped with ``eps``)."""
        eps_now = self.eps_at(step)
        if self._alpha is None:
            return {v: e if self.steps == 1 else 2.5 * e / self.steps for v, e in eps_now.items()}
        f = 1.0 if self.ramp_steps == 0 else min(1.0, max(step, 0) / self.ramp_steps)
        return {v: a * f for v, a in self._alpha.items()}

    # ------------------------------------------------------------------------------------------- hooks

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage != "fit":
            return
        check_protocol(pl_module, type(self).__name__, "action_loss")
        check_strategy(trainer, type(self).__name__)
        warn_if_metrics_collide(trainer, self)

    def _generator(self, device: torch.device, rank: int, counter: int, stream: int) -> torch.Generator:
        return seeded_generator(self._generators, device, self.seed, stream, rank, counter)

    def _check_l2_budget(self, views: Mapping[str, Tensor]) -> None:
        """Reject an l2 budget longer than the l2 diameter of a view's ``[0, 1]`` cube (once per view size)."""
        for v in self.target_views:
            shape = tuple(views[v].shape[1:])
            if (v, shape) in self._checked_shapes:
                continue
            diameter = l2_diameter(shape)
            if self._eps[v] > diameter:
                raise ValueError(
                    f"eps: the l2 budget {self._eps[v]!r} of view {v!r} exceeds the l2 diameter sqrt(C*H*W) = "
                    f"{diameter:.4g} of its {shape} images in [0, 1], so no valid image is that far from another; "
                    "an l2 eps bounds the norm of the whole view's perturbation in pixel units (the paper's l2 "
                    "ablation uses 2)"
                )
            self._checked_shapes.add((v, shape))

    def _loss_scale(self, trainer: L.Trainer) -> float:
        scaler = getattr(trainer.precision_plugin, "scaler", None)
        if scaler is None or not hasattr(scaler, "get_scale"):
            return 1.0
        scale = float(scaler.get_scale())
        return scale if math.isfinite(scale) and scale > 0 else 1.0

    @override
    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int):
        counter = self._batches_seen
        self._batches_seen += 1
        self._active_batch = False
        step = trainer.global_step
        views = views_of(batch, type(self).__name__, self.target_views)
        if self.norm == "l2":
            self._check_l2_budget(views)
        bsz = int(views[self.target_views[0]].shape[0])
        active = self.is_active(step)
        eps_now = self.eps_at(step)
        log = self._log_now = should_log(trainer)
        p = self.metrics_prefix
        if log:
            pl_module.log(f"{p}/active", float(active), on_step=True, on_epoch=False, batch_size=bsz)
            pl_module.log(f"{p}/eps", max(eps_now.values()), on_step=True, on_epoch=False, batch_size=bsz)
            if len(set(self._eps.values())) > 1:
                for v, e in eps_now.items():
                    pl_module.log(f"{p}/eps/{v}", e, on_step=True, on_epoch=False, batch_size=bsz)
        if not active:
            return
        self._active_batch = True
        if max(eps_now.values()) <= 0.0:  # start of the ramp: the perturbation is exactly 0
            return
        for v in self.target_views:  # before the attack clamps them into [0, 1] (one min/max pass per view)
            validate_view(views[v], key=f"views[{v!r}]", batch_size=bsz)

        device = views[self.target_views[0]].device
        gen = self._generator(device, trainer.global_rank, counter, _STREAM_ATTACK)

        def loss_fn(v: dict[str, Tensor]) -> Tensor:
            return pl_module.action_loss(replace_views(batch, v))

        scale = self._loss_scale(trainer)
        with (
            fork_rng_for(device),
            module_mode(pl_module, "current" if self.model_mode == "train" else "eval"),
            trainer.precision_plugin.forward_context(),
        ):
            adv = self._attack(
                loss_fn,
                views,
                eps_now,
                self.steps,
                alpha=self.alpha_at(step),
                norm=self.norm,
                target_views=self.target_views,
                generator=gen,
                loss_scale=scale,
            )
            with torch.no_grad():
                if self.log_clean_loss and log:
                    clean_loss = loss_fn(views).detach().float()
                    pl_module.log(f"{p}/clean_loss", clean_loss, on_step=True, on_epoch=False, batch_size=bsz)
                if self._guard_due(step):
                    self._run_guard(trainer, pl_module, loss_fn, views, adv, eps_now, counter, scale, bsz)

        if log:
            for v in self.target_views:
                linf, l2 = perturbation_norms(views[v], adv[v])
                pl_module.log(f"{p}/delta_linf/{v}", linf, on_step=True, on_epoch=False, batch_size=bsz)
                pl_module.log(f"{p}/delta_l2/{v}", l2, on_step=True, on_epoch=False, batch_size=bsz)
        batch["views"] = adv

    @override
    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if not self._active_batch:
            return
        self._active_batch = False
        if not self._log_now:
            return
        p = self.metrics_prefix
        loss = loss_of(outputs)
        if loss is not None:
            if pl_module.automatic_optimization:  # Lightning divides the returned loss by the accumulation
                loss = loss * trainer.accumulate_grad_batches
            bsz = int(batch["views"][self.target_views[0]].shape[0])
            pl_module.log(f"{p}/adv_loss", loss.detach().float(), on_step=True, on_epoch=False, batch_size=bsz)

    # ------------------------------------------------------------------------------------------- guard

    def _guard_due(self, step: int) -> bool:
        """Due at the first adversarial micro-batch at or after each multiple of ``guard_every_n_steps``."""
        return self.guard_every_n_steps is not None and step >= self._guard_next_step

    def _run_guard(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        loss_fn: Any,
        views: dict[str, Tensor],
        adv: dict[str, Tensor],
        eps_now: dict[str, float],
        counter: int,
        scale: float,
        bsz: int,
    ) -> None:
        """PGD-k check on the current batch vs the FGSM perturbation just computed (rank-local)."""
        assert self.guard_every_n_steps is not None
        self._guard_next_step = (trainer.global_step // self.guard_every_n_steps + 1) * self.guard_every_n_steps
        device = views[self.target_views[0]].device
        gen = self._generator(device, trainer.global_rank, counter, _STREAM_GUARD)
        clean = float(loss_fn(views))
        fgsm = float(loss_fn(adv))
        strong = pgd(
            loss_fn,
            views,
            eps_now,
            self.guard_steps,
            norm=self.norm,
            target_views=self.target_views,
            generator=gen,
            loss_scale=scale,
        )
        pgd_loss = float(loss_fn(strong))
        log = {"guard_clean_loss": clean, "guard_fgsm_loss": fgsm, "guard_pgd_loss": pgd_loss}
        log["guard_gap"] = pgd_loss - fgsm
        rise = pgd_loss - clean
        if rise > 1e-12:
            log["guard_efficiency"] = (fgsm - clean) / rise
        # written straight to the loggers: a guard step need not be one of the trainer's logging steps
        if trainer.is_global_zero:
            for logger in trainer.loggers:
                logger.log_metrics({f"{self.metrics_prefix}/{k}": v for k, v in log.items()}, step=trainer.global_step)
        self.last_guard = log
        step = trainer.global_step
        eff = log.get("guard_efficiency")
        if eff is not None and eff < self.guard_ratio:
            rank_zero_warn(
                f"FastATCallback guard (step {step}): FGSM reaches {eff:.0%} of the PGD-{self.guard_steps} loss "
                f"increase (clean {clean:.6g}, FGSM {fgsm:.6g}, PGD {pgd_loss:.6g}): catastrophic overfitting "
                "suspected (the single step no longer finds the ascent direction); lower eps or alpha, or use more "
                "attack steps"
            )

    # ------------------------------------------------------------------------------------------- state

    @override
    def state_dict(self) -> dict[str, Any]:
        return {"version": 1, **self._schedule_state(), "guard_next": self._guard_next_step}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._load_schedule_state(state_dict)  # with the window CollapseAlarm(action="swap") may have shrunk
        self._guard_next_step = int(state_dict.get("guard_next", 0))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(eps={self._eps}, steps={self.steps}, norm={self.norm!r}, views={self.views!r}, "
            f"prob={self.prob}, ramp_steps={self.ramp_steps}"
            + ("" if self.attack == "pgd" else f", attack={self.attack!r}")
            + ")"
        )


__all__ = ["FastATCallback", "l2_diameter"]
