r"""
Collapse alarm
==============

:class:`CollapseAlarm` watches the third-view shares that
:class:`~lightning_vrob.callbacks.view_reliance.ViewRelianceProbe` logs after each validation and acts (warn,
stop, raise the View Swap probability) when one view's share stays outside a band for several consecutive
validations. :func:`raise_swap_probability` is what ``action="swap"`` does to the trainer's scheduled callbacks:
it finds them by type (:class:`~lightning_vrob.callbacks.view_swap.ViewSwapCallback`,
:class:`~lightning_vrob.callbacks.fast_at.FastATCallback`) and replaces their step schedules with
:meth:`StepSchedule.raised <lightning_vrob.callbacks._schedule.StepSchedule.raised>` and
:meth:`StepSchedule.yielding_to <lightning_vrob.callbacks._schedule.StepSchedule.yielding_to>`, so AT and swap
stay exclusive; the callbacks save their own windows, so a resumed run continues with the raised probability.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal, TypeVar

import lightning as L
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn
from typing_extensions import override

from lightning_vrob._checks import is_real
from lightning_vrob.callbacks._common import NamedCallback, warn_if_metrics_collide
from lightning_vrob.callbacks._schedule import validate_int
from lightning_vrob.callbacks.fast_at import FastATCallback
from lightning_vrob.callbacks.view_swap import ViewSwapCallback

_C = TypeVar("_C", bound=Callback)


def _peers(trainer: Any, cls: type[_C]) -> list[_C]:
    """The trainer's callbacks that are instances of ``cls`` (subclasses included), in list order."""
    return [cb for cb in getattr(trainer, "callbacks", []) if isinstance(cb, cls)]


class CollapseAlarm(NamedCallback):
    r"""Warn (and optionally stop training or raise the View Swap probability) when view collapse sets in.

    The signal is a third-view *share* read from ``trainer.callback_metrics`` after each validation; by
    default both shares the :class:`~lightning_vrob.callbacks.view_reliance.ViewRelianceProbe` logs:

    - ``val/probe/grad_share_third``: the third view's part of the clean loss' input-gradient L1 mass;
    - ``val/probe/blackout_share_third``: the third view's part of the (positive) black-out loss increase.

    A share below ``low`` means the loss barely depends on the third view (**wrist-dominant**), above ``high``
    that it barely depends on the wrist view (**third-dominant**). A validation is *collapsed* when any
    (``require="any"``) or every (``require="all"``) monitored share is out of band in the same direction;
    monitors that are missing or not finite (``blackout_share_third`` is nan when no black-out raises the loss)
    are left out of the decision. After ``patience`` consecutive collapsed validations in one direction the
    alarm fires once: a warning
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
        name: tells several alarms in one Trainer apart: the streak is logged as ``val/alarm/<name>/consecutive``
            (None: ``val/alarm/consecutive``) and the state is saved under its own key. To watch a named probe,
            give its metric names as ``monitors`` (e.g. ``"val/probe/<name>/grad_share_third"``).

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

    metrics_root = "val/alarm"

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
        name: str | None = None,
    ) -> None:
        super().__init__(name)
        if isinstance(monitors, str) or not monitors or not all(isinstance(m, str) and m for m in monitors):
            raise ValueError(f"monitors: expected a non-empty sequence of metric names, got {monitors!r}")
        for name, v in (
            ("low", low),
            ("high", high),
            ("swap_increment", swap_increment),
            ("max_swap_prob", max_swap_prob),
        ):
            if not is_real(v, 0, 1):
                raise ValueError(f"{name}: expected a number in [0, 1], got {v!r}")
        if not low < high:
            raise ValueError(f"low, high: expected low < high, got low={low!r}, high={high!r}")
        self._patience = validate_int("patience", patience, minimum=1)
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
        self.fired: list[dict[str, Any]] = []
        """One entry per firing: ``step``, ``direction`` (``"wrist"`` or ``"third"`` dominant) and the values."""
        self.history: list[dict[str, Any]] = []
        """One entry per counted validation: ``step``, ``direction`` (None if healthy), ``count``."""

    @override
    def _state_key_arguments(self) -> dict[str, Any]:
        return dict(
            monitors=self._monitors,
            low=self._low,
            high=self._high,
            patience=self._patience,
            require=self._require,
            action=self._action,
        )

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

    @override
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self._action == "swap" and stage == "fit" and not _peers(trainer, ViewSwapCallback):
            raise ValueError(
                "action: CollapseAlarm(action='swap') raises the View Swap probability, but the trainer has no "
                "ViewSwapCallback; add one (it may start at prob=0) or use action='warn'/'stop'"
            )
        warn_if_metrics_collide(trainer, self)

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
            logger.log_metrics(
                {f"{self.metrics_prefix}/consecutive": float(self._count)}, step=int(trainer.global_step)
            )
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
        return fired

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
        }

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._count = int(state_dict.get("count", 0))
        self._direction = state_dict.get("direction")
        self.fired = [dict(f) for f in state_dict.get("fired", [])]
        self.history = [dict(h) for h in state_dict.get("history", [])]


def raise_swap_probability(trainer: Any, increment: float, max_prob: float = 1.0) -> list[tuple[float, float]]:
    """Raise the step probability of every ``ViewSwapCallback`` of ``trainer`` by ``increment`` (capped).

    The swap window ``[offset, offset + prob)`` of the shared step schedule grows upwards when it fits in
    ``[0, 1)`` and downwards otherwise (:meth:`StepSchedule.raised`); the windows of ``FastATCallback`` instances
    with the same schedule seed give up the steps the swap takes (:meth:`StepSchedule.yielding_to`), so AT and
    swap stay mutually exclusive and the paper's SFT->AT+Swap split (AT ``[0, 0.75)``, swap ``[0.75, 1)``) becomes
    e.g. AT ``[0, 0.5)``, swap ``[0.5, 1)``. Callbacks are found by type, subclasses included.

    Returns:
        ``(old, new)`` probability per View Swap callback.
    """
    changes = []
    attacks = _peers(trainer, FastATCallback)
    for swap in _peers(trainer, ViewSwapCallback):
        old = swap.schedule
        swap.schedule = old.raised(increment, max_prob)
        for at in attacks:
            at.schedule = at.schedule.yielding_to(swap.schedule)
        changes.append((old.prob, swap.schedule.prob))
    return changes


__all__ = ["CollapseAlarm", "raise_swap_probability"]
