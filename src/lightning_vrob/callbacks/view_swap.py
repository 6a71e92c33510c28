r"""
View Swap
=========

:class:`ViewSwapCallback` implements the paper's View Swap (Sec. 5.1): on a fraction ``prob`` of the optimiser
steps, every sample of the batch gets one of its two views (chosen uniformly) replaced by the same view of
another sample, ``sigma(i)`` for a random derangement ``sigma`` of the minibatch. The other view, the
instruction, proprio and the action target stay, so the swapped view is plausible but unreliable for the
current task. ``mode="dropout"`` is the matched View Dropout baseline (the chosen view is blacked out),
``mode="noise"`` replaces it by uniform noise.

Like :class:`~lightning_vrob.callbacks.fast_at.FastATCallback`, the callback edits ``batch["views"]`` in
``on_train_batch_start``, decides on/off per optimiser step from ``(schedule_seed, trainer.global_step)``
(the same on every rank) and draws its randomness from ``(seed, global rank, micro-batch counter)``, which is
in its ``state_dict`` (resumed runs reproduce the swaps). The cost is two batched gathers: no forward pass.

Composition with Fast-AT, the paper's SFT->AT+Swap (AT on 75% of steps, Swap on 25%, mutually exclusive):
give both callbacks the same ``schedule_seed`` and disjoint windows, i.e. ``FastATCallback(prob=0.75)`` and
``ViewSwapCallback(prob=0.25, schedule_offset=0.75)``, or use :func:`at_plus_swap`. With overlapping windows
both act on the same steps, in the order of the Trainer's callback list (ViewSwap first = attack the swapped
views).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn
from typing_extensions import override

from lightning_vrob.batch import validate_view
from lightning_vrob.callbacks._common import (
    ScheduledCallback,
    resolve_view_choice,
    should_log,
    views_of,
    warn_if_metrics_collide,
)
from lightning_vrob.callbacks._schedule import mix_seed, validate_prob
from lightning_vrob.callbacks.fast_at import FastATCallback
from lightning_vrob.conditions import VIEW_NAMES
from lightning_vrob.views import dropout_views, swap_views

_STREAM_SWAP = 0x5AA9
MODES = ("swap", "dropout", "noise")


class ViewSwapCallback(ScheduledCallback):
    r"""Replace one view per sample by the same view of another sample (or black it out) on a fraction of steps.

    Logged on the steps the trainer writes to its loggers (``log_every_n_steps``): ``train/swap/active`` (0/1)
    and, on active steps, ``train/swap/frac_third`` (fraction of the batch whose third-person view was replaced)
    and ``train/swap/frac_samples`` (fraction of the batch with a replaced view).

    Several instances may share a Trainer: each one's checkpoint state is stored under a :attr:`state_key` built
    from the arguments that tell them apart.

    Args:
        prob: fraction of optimiser steps with a swap (0.25, the paper).
        mode: ``"swap"`` (View Swap), ``"dropout"`` (black-out of the chosen view, the matched baseline) or
            ``"noise"`` (``U(0, 1)`` pixels).
        views: views that may be chosen: ``"both"`` (uniform choice, the paper), ``"third"`` or ``"wrist"``.
        sample_prob: fraction of the samples of an active step that are changed (1.0, the paper).
        seed: seed of the per-batch draws (offset by the global rank).
        schedule_seed: seed of the step schedule (share it with ``FastATCallback`` for exclusive steps).
        schedule_offset: the step is active when ``u(schedule_seed, step)`` is in
            ``[schedule_offset, schedule_offset + prob)``.
        name: tells several instances in one Trainer apart: their metrics are logged as ``train/swap/<name>/...``
            (None: ``train/swap/...``) and their state is saved under their own key.

    Raises:
        ValueError: an argument is invalid (the message names the argument and the value).
        MisconfigurationException: a batch is not a dict with ``batch["views"]`` holding both views.
        BatchContractError: on a step it edits, a view it may replace that is not a float tensor (B, 3, H, W) of
            finite values in ``[0, 1]`` (:func:`~lightning_vrob.batch.validate_view`: e.g. uint8 or 0-255 frames).

    A batch of size 1 cannot be swapped: the callback warns once and leaves such batches unchanged.

    Example::

        from lightning import Trainer
        trainer = Trainer(callbacks=[ViewSwapCallback(prob=0.25)])        # SFT->Swap
        trainer = Trainer(callbacks=at_plus_swap(at_prob=0.75))           # SFT->AT+Swap

    >>> cb = ViewSwapCallback(prob=0.25, schedule_offset=0.75)
    >>> round(sum(cb.is_active(t) for t in range(10_000)) / 10_000, 2)
    0.25
    >>> ViewSwapCallback(mode="shuffle")
    Traceback (most recent call last):
    ...
    ValueError: mode: expected one of ['swap', 'dropout', 'noise'], got 'shuffle'
    """

    metrics_root = "train/swap"

    def __init__(
        self,
        prob: float = 0.25,
        *,
        mode: Literal["swap", "dropout", "noise"] = "swap",
        views: Literal["both", "third", "wrist"] = "both",
        sample_prob: float = 1.0,
        seed: int = 0,
        schedule_seed: int = 0,
        schedule_offset: float = 0.0,
        name: str | None = None,
    ) -> None:
        super().__init__(name)
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
        self.target_views = resolve_view_choice(views)
        self.mode = mode
        self.views = views
        self.sample_prob = validate_prob("sample_prob", sample_prob)
        self._set_schedule(prob, schedule_offset, schedule_seed, seed)
        self._warned_single = False

    @override
    def _state_key_arguments(self) -> dict[str, Any]:
        return dict(
            mode=self.mode,
            views=self.views,
            prob=self._init_schedule.prob,
            schedule_offset=self._init_schedule.offset,
            sample_prob=self.sample_prob,
            seed=self._init_seed,
        )

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit":
            warn_if_metrics_collide(trainer, self)

    @override
    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int):
        counter = self._batches_seen
        self._batches_seen += 1
        views = views_of(batch, type(self).__name__, VIEW_NAMES)
        bsz = int(views[VIEW_NAMES[0]].shape[0])
        active = self.is_active(trainer.global_step)
        if active and self.mode == "swap" and bsz < 2:
            if not self._warned_single:
                rank_zero_warn(
                    f"ViewSwapCallback: a batch of size {bsz} cannot be swapped (no other sample to take a view "
                    "from); such batches are left unchanged (warned once)"
                )
                self._warned_single = True
            active = False
        log = should_log(trainer)
        p = self.metrics_prefix
        if log:
            pl_module.log(f"{p}/active", float(active), on_step=True, on_epoch=False, batch_size=bsz)
        if not active:
            return
        for v in self.target_views:  # the views it edits follow the contract (one min/max pass per view)
            validate_view(views[v], key=f"views[{v!r}]", batch_size=bsz)
        device = views[VIEW_NAMES[0]].device
        gen = torch.Generator(device=device if self.mode == "noise" else "cpu")
        gen.manual_seed(mix_seed(self.seed, _STREAM_SWAP, trainer.global_rank, counter))
        weights = {v: (1.0 if v in self.target_views else 0.0) for v in VIEW_NAMES}
        if self.mode == "swap":
            new, chosen, _ = swap_views(views, gen, weights, sample_prob=self.sample_prob)
        else:
            fill = "black" if self.mode == "dropout" else "noise"
            new, chosen = dropout_views(views, gen, weights, sample_prob=self.sample_prob, fill=fill)
        batch["views"] = new
        if log:
            frac_third = float((chosen == 0).sum()) / bsz
            frac_samples = float((chosen >= 0).sum()) / bsz
            pl_module.log(f"{p}/frac_third", frac_third, on_step=True, on_epoch=False, batch_size=bsz)
            pl_module.log(f"{p}/frac_samples", frac_samples, on_step=True, on_epoch=False, batch_size=bsz)

    @override
    def state_dict(self) -> dict[str, Any]:
        return {"version": 1, **self._schedule_state(), "warned": self._warned_single}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._load_schedule_state(state_dict)  # with the probability CollapseAlarm(action="swap") may have raised
        self._warned_single = bool(state_dict.get("warned", False))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(prob={self.prob}, mode={self.mode!r}, views={self.views!r})"


def at_plus_swap(
    at_prob: float = 0.75,
    swap_prob: float | None = None,
    *,
    exclusive: bool = True,
    schedule_seed: int = 0,
    mode: Literal["swap", "dropout", "noise"] = "swap",
    swap_views: Literal["both", "third", "wrist"] = "both",
    sample_prob: float = 1.0,
    swap_seed: int = 0,
    swap_kwargs: Mapping[str, Any] | None = None,
    **fast_at_kwargs: Any,
) -> list[Callback]:
    """The paper's SFT->AT+Swap callbacks ``[at, swap]``: Fast-AT on ``at_prob`` of the steps, View Swap on the others.

    This is the one place the AT/Swap composition rule is coded. Both callbacks share ``schedule_seed``; with
    ``exclusive=True`` (the paper) AT takes the window ``[0, at_prob)`` and the swap ``[at_prob, at_prob +
    swap_prob)`` of the per-step uniform number, so no step has both. With ``exclusive=False`` both windows
    start at 0: the swap's steps are a subset of AT's (or the reverse) and on the shared steps both act, in the
    order of the Trainer's callback list; put the swap first (``callbacks=[swap, at]``) to attack the swapped
    views.

    Args:
        at_prob: fraction of adversarial steps (0.75).
        swap_prob: fraction of swap steps (default ``1 - at_prob``); ``at_prob + swap_prob <= 1`` when exclusive.
        exclusive: give the two disjoint windows (True) or let them overlap from 0 (False).
        schedule_seed: the shared schedule seed.
        mode: the view intervention (``"dropout"`` gives the paper's AT+Dropout ablation).
        swap_views: views the swap may choose (``ViewSwapCallback(views=...)``).
        sample_prob: fraction of the samples of a swap step that are changed.
        swap_seed: seed of the swap draws.
        swap_kwargs: arguments of :class:`ViewSwapCallback` under its own names (``mode``, ``views``,
            ``sample_prob``, ``seed``, ``name``), the counterpart of ``**fast_at_kwargs``; a key given here takes
            the place of the parameter above (``views`` of ``swap_views``, ``seed`` of ``swap_seed``).
        **fast_at_kwargs: forwarded to :class:`~lightning_vrob.callbacks.fast_at.FastATCallback` (``eps``, ...).

    Raises:
        ValueError: a probability is out of range, ``at_prob + swap_prob > 1`` with ``exclusive=True``, or
            ``swap_kwargs`` sets the schedule (``prob``, ``schedule_seed``, ``schedule_offset``: this function's).

    Example:
        >>> at, swap = at_plus_swap(0.75)
        >>> sum(at.is_active(t) for t in range(1000)) + sum(swap.is_active(t) for t in range(1000))
        1000
        >>> at, swap = at_plus_swap(0.75, 0.25, exclusive=False)
        >>> all(at.is_active(t) for t in range(1000) if swap.is_active(t))
        True
    """
    validate_prob("at_prob", at_prob)
    swap_prob = 1.0 - at_prob if swap_prob is None else validate_prob("swap_prob", swap_prob)
    if not isinstance(exclusive, bool):
        raise ValueError(f"exclusive: expected a bool, got {exclusive!r}")
    if exclusive and at_prob + swap_prob > 1.0 + 1e-12:
        raise ValueError(
            f"swap_prob: at_prob + swap_prob must be <= 1 with exclusive=True, got at_prob={at_prob}, "
            f"swap_prob={swap_prob}"
        )
    swap_options = {"mode": mode, "views": swap_views, "sample_prob": sample_prob, "seed": swap_seed}
    swap_options.update(swap_kwargs or {})
    owned = sorted({"prob", "schedule_seed", "schedule_offset"} & set(swap_options))
    if owned:
        raise ValueError(f"swap_kwargs: {owned} set the schedule, which at_plus_swap composes; got {swap_kwargs!r}")
    at = FastATCallback(prob=at_prob, schedule_seed=schedule_seed, schedule_offset=0.0, **fast_at_kwargs)
    offset = at_prob if exclusive else 0.0
    swap = ViewSwapCallback(swap_prob, schedule_seed=schedule_seed, schedule_offset=offset, **swap_options)
    return [at, swap]
