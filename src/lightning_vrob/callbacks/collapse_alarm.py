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
:func:`replay_alarm` runs the same decision offline over a logged sequence of shares (e.g. a run's ``metrics.csv``)
and returns what the callback would have recorded (:class:`AlarmReplay`). :func:`reference_bands` reads per-share
healthy bands off a reference run known to use both views (the user's own SFT run), for ``CollapseAlarm(bands=...)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, TypeVar

import lightning as L
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn
from typing_extensions import override

from lightning_vrob._checks import is_int, is_real
from lightning_vrob.callbacks._common import NamedCallback, warn_if_metrics_collide
from lightning_vrob.callbacks._schedule import validate_int
from lightning_vrob.callbacks.fast_at import FastATCallback
from lightning_vrob.callbacks.view_swap import ViewSwapCallback

_C = TypeVar("_C", bound=Callback)


def _peers(trainer: Any, cls: type[_C]) -> list[_C]:
    """The trainer's callbacks that are instances of ``cls`` (subclasses included), in list order."""
    return [cb for cb in getattr(trainer, "callbacks", []) if isinstance(cb, cls)]


_Direction = Literal["wrist", "third"]
DEFAULT_MONITORS = ("val/probe/grad_share_third", "val/probe/blackout_share_third")
"""The shares :class:`~lightning_vrob.callbacks.view_reliance.ViewRelianceProbe` logs that the alarm watches."""


def _check_decision_args(low: Any, high: Any, patience: Any, require: Any) -> tuple[float, float, int]:
    """Validate the decision arguments shared by :class:`CollapseAlarm` and :func:`replay_alarm`.

    Returns:
        ``(low, high, patience)`` as float, float, int.

    Raises:
        ValueError: an argument is out of range (the message names it and its value).
    """
    for name, v in (("low", low), ("high", high)):
        if not is_real(v, 0, 1):
            raise ValueError(f"{name}: expected a number in [0, 1], got {v!r}")
    if not low < high:
        raise ValueError(f"low, high: expected low < high, got low={low!r}, high={high!r}")
    patience = validate_int("patience", patience, minimum=1)
    if require not in ("any", "all"):
        raise ValueError(f"require: expected 'any' or 'all', got {require!r}")
    return float(low), float(high), patience


_Band = tuple[float, float]


def _is_list_like(x: Any) -> bool:
    """A sized, ordered collection that is not a string or a mapping (a list, tuple, range, numpy array ...)."""
    return not isinstance(x, (str, bytes, Mapping)) and hasattr(x, "__len__") and hasattr(x, "__getitem__")


def _check_bands(bands: Any, monitors: Sequence[str]) -> dict[str, _Band]:
    """Validate per-monitor bands: a mapping of monitored names to ``(low, high)`` with ``0 <= low < high <= 1``.

    Returns:
        ``{monitor: (low, high)}`` as floats.

    Raises:
        ValueError: ``bands`` is not such a mapping, names a metric outside ``monitors`` or holds a bad pair (the
            message names the key and its value).
    """
    if not isinstance(bands, Mapping):
        raise ValueError(f"bands: expected a mapping of monitor names to (low, high), got {type(bands).__name__}")
    out: dict[str, _Band] = {}
    for m, band in bands.items():
        if m not in monitors:
            raise ValueError(f"bands: {m!r} is not among the monitors {list(monitors)}")
        ok = _is_list_like(band) and len(band) == 2 and all(is_real(v, 0, 1) for v in band) and band[0] < band[1]
        if not ok:
            raise ValueError(f"bands[{m!r}]: expected (low, high) with 0 <= low < high <= 1, got {band!r}")
        out[m] = (float(band[0]), float(band[1]))
    return out


def _monitor_bands(
    bands: Any, monitors: Sequence[str], low: float, high: float
) -> tuple[dict[str, _Band], dict[str, _Band]]:
    """The given per-monitor bands (checked; empty for None) and every monitor's band, ``(low, high)`` where none
    was given: what :class:`CollapseAlarm` and :func:`replay_alarm` decide with."""
    given = _check_bands(bands, monitors) if bands is not None else {}
    return given, {m: given.get(m, (low, high)) for m in monitors}


def _check_monitors(monitors: Any) -> None:
    """Check that ``monitors`` is a non-empty sequence of metric names.

    Raises:
        ValueError: it is not (the message names it and its value).
    """
    if isinstance(monitors, str) or not monitors or not all(isinstance(m, str) and m for m in monitors):
        raise ValueError(f"monitors: expected a non-empty sequence of metric names, got {monitors!r}")


def _finite_shares(monitors: Sequence[str], get: Callable[[str], Any]) -> tuple[dict[str, float], list[str]]:
    """The monitored values that are present and finite, and the names of those that are not.

    Args:
        monitors: metric names, in order.
        get: returns a metric's value (a number, a 0-d tensor, or None when it is missing).

    Returns:
        ``({name: value}, [missing or non-finite names])``.
    """
    values: dict[str, float] = {}
    missing: list[str] = []
    for m in monitors:
        v = get(m)
        v = float(v) if v is not None else float("nan")
        if math.isfinite(v):
            values[m] = v
        else:
            missing.append(m)
    return values, missing


def _classify(values: Mapping[str, float], bands: Mapping[str, _Band], require: str) -> _Direction | None:
    """Collapse direction of one validation's shares: ``"wrist"``, ``"third"`` or None (healthy or mixed).

    ``bands`` holds each monitor's ``(low, high)``.
    """
    flags: list[_Direction | None] = [
        ("wrist" if v < bands[m][0] else "third" if v > bands[m][1] else None) for m, v in values.items()
    ]
    if require == "all":
        return flags[0] if flags and flags[0] is not None and all(f == flags[0] for f in flags) else None
    seen = {f for f in flags if f is not None}
    return seen.pop() if len(seen) == 1 else None


@dataclasses.dataclass(frozen=True)
class _Decision:
    """One counted validation: its verdict, the streak it leaves and whether the alarm fires."""

    verdict: _Direction | None  # this validation's collapse direction (None: healthy or mixed)
    count: int  # length of the streak including this validation (what is logged and kept in the history)
    direction: _Direction | None  # direction of the streak
    fired: _Direction | None  # the streak's direction when it reaches ``patience`` here, else None

    @property
    def next_count(self) -> int:
        """The streak carried to the next validation: restarted after a firing."""
        return 0 if self.fired is not None else self.count


def _decide(
    values: Mapping[str, float],
    count: int,
    direction: _Direction | None,
    *,
    bands: Mapping[str, _Band],
    patience: int,
    require: str,
) -> _Decision:
    """The alarm's decision at one validation with at least one finite monitored share.

    A healthy or mixed validation resets the streak, one in the streak's direction extends it, one in the other
    direction starts a new streak; the alarm fires when the streak reaches ``patience``.

    Args:
        values: the finite monitored shares of this validation (non-empty).
        count: the streak carried from the previous counted validation.
        direction: that streak's direction.
        bands: each monitor's healthy band ``(low, high)``.
        patience: streak length that fires.
        require: ``"any"`` or ``"all"``.

    Returns:
        The :class:`_Decision`.
    """
    verdict = _classify(values, bands, require)
    if verdict is None:
        count, direction = 0, None
    elif verdict == direction:
        count += 1
    else:
        count, direction = 1, verdict
    return _Decision(verdict, count, direction, direction if count >= patience else None)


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
    skipped (they neither count nor reset). A monitor not logged during this validation (a
    ``ViewRelianceProbe(every_n_epochs=k)`` that did not run: ``trainer.callback_metrics`` still holds its previous
    value) is stale and left out the same way, so the streak counts probe measurements, never one measurement twice.
    :func:`replay_alarm` runs the same decision offline over logged values.

    The band can also be set per monitor (``bands``), e.g. read off the user's own SFT run with
    :func:`reference_bands`: the closed-loop study found that a healthy run's shares depend on the encoder (a
    from-scratch CNN's SFT sat at 0.32-0.66, an ImageNet MobileNetV2's at 0.14-0.28), so no one fixed band suits both
    (``docs/results.md``, section 11).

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
        bands: per-monitor healthy bands ``{monitor: (low, high)}`` (e.g. from :func:`reference_bands`); a
            monitor without one uses ``low`` and ``high``.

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
        monitors: Sequence[str] = DEFAULT_MONITORS,
        low: float = 0.2,
        high: float = 0.8,
        patience: int = 3,
        require: Literal["any", "all"] = "any",
        action: Literal["warn", "stop", "swap"] = "warn",
        swap_increment: float = 0.25,
        max_swap_prob: float = 0.5,
        name: str | None = None,
        bands: Mapping[str, tuple[float, float]] | None = None,
    ) -> None:
        super().__init__(name)
        _check_monitors(monitors)
        self._low, self._high, self._patience = _check_decision_args(low, high, patience, require)
        for name, v in (("swap_increment", swap_increment), ("max_swap_prob", max_swap_prob)):
            if not is_real(v, 0, 1):
                raise ValueError(f"{name}: expected a number in [0, 1], got {v!r}")
        if action not in ("warn", "stop", "swap"):
            raise ValueError(f"action: expected 'warn', 'stop' or 'swap', got {action!r}")
        if action == "swap" and swap_increment <= 0:
            raise ValueError(f"swap_increment: expected > 0 with action='swap', got {swap_increment!r}")
        self._monitors = tuple(monitors)
        self._given_bands, self._bands = _monitor_bands(bands, self._monitors, self._low, self._high)
        self._require = require
        self._action = action
        self._swap_increment = float(swap_increment)
        self._max_swap_prob = float(max_swap_prob)
        self._count = 0
        self._direction: _Direction | None = None
        self._missing_warned = False
        self._before: dict[str, Any] = {}  # the monitors' tensors when the current validation started
        self.fired: list[dict[str, Any]] = []
        """One entry per firing: ``step``, ``direction`` (``"wrist"`` or ``"third"`` dominant) and the values."""
        self.history: list[dict[str, Any]] = []
        """One entry per counted validation: ``step``, ``direction`` (None if healthy), ``count``."""

    @override
    def _state_key_arguments(self) -> dict[str, Any]:
        # bands enter the key only when given, so checkpoints saved before they existed still restore
        args: dict[str, Any] = dict(monitors=self._monitors, low=self._low, high=self._high)
        if self._given_bands:
            args["bands"] = self._given_bands
        return dict(**args, patience=self._patience, require=self._require, action=self._action)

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
        return _classify(values, {m: self._bands.get(m, (self._low, self._high)) for m in values}, self._require)

    @property
    def bands(self) -> dict[str, tuple[float, float]]:
        """Each monitor's healthy band ``(low, high)``."""
        return dict(self._bands)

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
        before = self._before
        # Lightning keeps an unlogged metric's tensor object in callback_metrics: the same object as at the start of
        # this validation means nothing logged it since (a probe that did not run); a fresh log is a new tensor
        stale = {k for k, v in before.items() if v is not None and metrics.get(k) is v}
        self._before = {}
        values, missing = _finite_shares([m for m in self._monitors if m not in stale], metrics.get)
        if stale and not values:
            return None
        if missing and not self._missing_warned:
            rank_zero_warn(
                f"CollapseAlarm: metric {missing[0]!r} is missing or not finite at step {trainer.global_step}; it is "
                "left out of this validation's decision (is ViewRelianceProbe among the callbacks? "
                "blackout_share_third is nan when no black-out raises the loss). Available: "
                f"{sorted(k for k in metrics if k.startswith('val/'))} (warned once)"
            )
            self._missing_warned = True
        if not values:
            return None
        d = _decide(
            values,
            self._count,
            self._direction,
            bands=self._bands,
            patience=self._patience,
            require=self._require,
        )
        self._count, self._direction = d.next_count, d.direction  # the same state flow as replay_alarm
        self.history.append({"step": int(trainer.global_step), "direction": d.verdict, "count": d.count})
        for logger in getattr(trainer, "loggers", []):
            logger.log_metrics({f"{self.metrics_prefix}/consecutive": float(d.count)}, step=int(trainer.global_step))
        if d.fired is None:
            return None
        fired = d.fired
        self.fired.append({"step": int(trainer.global_step), "direction": fired, "values": values})
        shown = ", ".join(
            f"{k}={v:.3f} (healthy [{self._bands[k][0]:.3g}, {self._bands[k][1]:.3g}])" for k, v in values.items()
        )
        rank_zero_warn(
            f"CollapseAlarm: {fired}-dominant view collapse for {self._patience} consecutive validations at step "
            f"{trainer.global_step} ({shown}); action={self._action!r}"
        )
        if self._action == "stop":
            trainer.should_stop = True
        elif self._action == "swap":
            for old, new in raise_swap_probability(trainer, self._swap_increment, self._max_swap_prob):
                rank_zero_warn(f"CollapseAlarm: ViewSwapCallback probability {old:.3f} -> {new:.3f}")
        return fired

    @override
    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._before = {k: trainer.callback_metrics.get(k) for k in self._monitors}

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


@dataclasses.dataclass(frozen=True)
class AlarmReplay:
    """What a :class:`CollapseAlarm` would have recorded over a logged sequence of validations.

    Attributes:
        history: one entry per counted validation, as :attr:`CollapseAlarm.history` (``step``, ``direction``
            of that validation or None, ``count``: the streak including it).
        fired: one entry per firing, as :attr:`CollapseAlarm.fired` (``step``, ``direction``, ``values``).
        skipped: steps of the validations with no finite monitored value (neither counted nor reset).
    """

    history: list[dict[str, Any]]
    fired: list[dict[str, Any]]
    skipped: list[int]

    @property
    def fired_steps(self) -> list[int]:
        """Steps at which the alarm fires, in order."""
        return [f["step"] for f in self.fired]

    @property
    def counts(self) -> dict[int, int]:
        """Streak length at each counted validation's step."""
        return {h["step"]: h["count"] for h in self.history}


def _rows(values: Any) -> tuple[list[Mapping[str, Any]], list[str]]:
    """Per-validation value mappings and the metric names seen, in first-seen order (checks ``values``)."""
    if isinstance(values, Mapping):
        if not values or not all(isinstance(k, str) and _is_list_like(v) for k, v in values.items()):
            raise ValueError(
                f"values: expected a non-empty mapping of metric names to sequences of values, got {values!r}"
            )
        lengths = {k: len(v) for k, v in values.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"values: expected sequences of one length, got lengths {lengths}")
        columns = {k: list(v) for k, v in values.items()}
        n = next(iter(lengths.values()))
        return [{k: v[i] for k, v in columns.items()} for i in range(n)], list(values)
    if not _is_list_like(values) or not all(isinstance(r, Mapping) for r in values):
        raise ValueError(
            "values: expected a mapping of metric names to sequences or a sequence of per-validation mappings, "
            f"got {type(values).__name__}"
        )
    return list(values), list(dict.fromkeys(k for r in values for k in r))


def replay_alarm(
    values: Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]],
    steps: Sequence[int],
    *,
    monitors: Sequence[str] | None = None,
    low: float = 0.2,
    high: float = 0.8,
    patience: int = 3,
    require: Literal["any", "all"] = "any",
    bands: Mapping[str, tuple[float, float]] | None = None,
) -> AlarmReplay:
    """Replay :class:`CollapseAlarm`'s decision over logged validations, without a trainer.

    The same code decides as in the callback (the finite-value filter, the band, the streak and its restart after
    a firing), so for the values a callback saw at its validations the result equals its ``history`` and
    ``fired``; it warns and acts on nothing. Missing (None) or non-finite values are left out of a validation's
    decision; a validation without any finite monitored value is skipped (listed in :attr:`AlarmReplay.skipped`).

    Args:
        values: the monitored shares per validation: ``{metric: [value per validation]}`` or one mapping per
            validation (``{metric: value}``, e.g. rows of a ``metrics.csv``).
        steps: the trainer's ``global_step`` at each validation, one per entry of ``values``.
        monitors: the metric names to decide on (None: every name in ``values``, in first-seen order).
        low: lower edge of the healthy band (share below: wrist-dominant).
        high: upper edge of the healthy band (share above: third-dominant).
        patience: consecutive collapsed validations before firing.
        require: ``"any"`` or ``"all"`` monitored shares out of band.
        bands: per-monitor healthy bands, as :class:`CollapseAlarm`'s.

    Returns:
        The :class:`AlarmReplay`.

    Raises:
        ValueError: ``values`` is neither form or its sequences differ in length; ``steps`` does not give one
            integer per validation; ``monitors`` is empty or not names; ``low``, ``high``, ``patience`` or
            ``require`` is out of range, or ``bands`` is malformed (the same messages as :class:`CollapseAlarm`).

    Example:
        >>> r = replay_alarm({"val/probe/grad_share_third": [0.5, 0.1, 0.1, 0.1]}, [1000, 2000, 3000, 4000], patience=2)
        >>> r.fired_steps, r.counts
        ([3000], {1000: 0, 2000: 1, 3000: 2, 4000: 1})
    """
    low, high, patience = _check_decision_args(low, high, patience, require)
    rows, names = _rows(values)
    if not _is_list_like(steps) or len(steps) != len(rows):
        got = f"{len(steps)} steps" if _is_list_like(steps) else repr(steps)
        raise ValueError(f"steps: expected one step per validation ({len(rows)}), got {got}")
    bad_step = next((s for s in steps if not is_int(s, numpy=True)), None)
    if bad_step is not None:
        raise ValueError(f"steps: expected integers (the trainer's global_step), got {bad_step!r}")
    if monitors is None:
        monitors = names
    _check_monitors(monitors)
    _, per_monitor = _monitor_bands(bands, monitors, low, high)
    count = 0
    direction: _Direction | None = None
    history: list[dict[str, Any]] = []
    fired: list[dict[str, Any]] = []
    skipped: list[int] = []
    for step, row in zip(steps, rows, strict=True):
        try:
            shares, _ = _finite_shares(monitors, row.get)
        except (TypeError, ValueError) as err:
            bad = {m: row.get(m) for m in monitors}
            raise ValueError(f"values: expected numbers or None, got {bad!r} at step {step!r}") from err
        if not shares:
            skipped.append(int(step))
            continue
        d = _decide(shares, count, direction, bands=per_monitor, patience=patience, require=require)
        count, direction = d.next_count, d.direction  # the same state flow as CollapseAlarm.update
        history.append({"step": int(step), "direction": d.verdict, "count": d.count})
        if d.fired is not None:
            fired.append({"step": int(step), "direction": d.fired, "values": shares})
    return AlarmReplay(history, fired, skipped)


def reference_bands(
    values: Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]],
    *,
    monitors: Sequence[str] = DEFAULT_MONITORS,
    ratio: float = 0.5,
) -> dict[str, tuple[float, float]]:
    """Per-monitor healthy bands read off a reference run that uses both views (e.g. the user's own SFT run).

    A monitor's band is ``(ratio * smallest, 1 - ratio * (1 - largest))`` over the reference's validations: with
    the default 0.5 a share has to fall to half the reference's smallest value (or its complement, the wrist's part,
    to half the reference's smallest) to count as collapsed. Why relative to a reference: how much a healthy
    policy's loss leans on each view depends on the encoder and the task (``docs/results.md``, section 11: a fixed
    band that suited a from-scratch CNN false-alarmed on an ImageNet encoder's healthy runs). The reference must be a
    run known to need both views in the closed loop (its regime ``both_needed``); leave out the probe that
    :class:`~lightning_vrob.callbacks.view_reliance.ViewRelianceProbe` runs before training (``at_start``), which
    measures untrained weights: from the probe's ``history`` (kept in the run's checkpoints), the entries with
    ``step > 0``.

    Args:
        values: the reference's logged shares per validation, in either form :func:`replay_alarm` takes (e.g. its
            probe's ``history`` or the validation rows of its ``metrics.csv``, as numbers); None and non-finite
            values are left out, other keys ignored.
        monitors: the metric names to calibrate (default: the alarm's).
        ratio: in ``(0, 1)``: how far, as a fraction of the reference's margin to 0 (or 1), a share may go.

    Returns:
        ``{monitor: (low, high)}``, to pass as ``bands`` to :class:`CollapseAlarm` or :func:`replay_alarm`.

    Raises:
        ValueError: ``values`` is in neither form, ``monitors`` is empty or not names, ``ratio`` is outside
            ``(0, 1)``, or a monitor has no finite value in ``[0, 1]`` (the message names it).

    Example:
        >>> history = [{"step": 0, "val/probe/grad_share_third": 0.41}, {"step": 1000, "val/probe/grad_share_third": 0.28},
        ...            {"step": 2000, "val/probe/grad_share_third": 0.21}]  # a ViewRelianceProbe's, at_start first
        >>> reference_bands([h for h in history if h["step"] > 0], monitors=["val/probe/grad_share_third"])
        {'val/probe/grad_share_third': (0.105, 0.64)}
    """
    if not is_real(ratio, 0, 1) or not 0 < ratio < 1:
        raise ValueError(f"ratio: expected a number in (0, 1), got {ratio!r}")
    rows, names = _rows(values)
    _check_monitors(monitors)
    bands: dict[str, tuple[float, float]] = {}
    for m in monitors:
        try:
            seen = [v for r in rows for v in _finite_shares([m], r.get)[0].values()]
        except (TypeError, ValueError) as err:
            raise ValueError(f"values: expected numbers or None for {m!r}") from err
        if not seen:
            raise ValueError(f"values: no finite value of {m!r} in the reference (is it logged? available: {names})")
        if not all(0 <= v <= 1 for v in seen):
            raise ValueError(f"values: {m!r} is a share in [0, 1], got values from {min(seen)} to {max(seen)}")
        bands[m] = (round(ratio * min(seen), 6), round(1 - ratio * (1 - max(seen)), 6))
    return bands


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


__all__ = [
    "DEFAULT_MONITORS",
    "AlarmReplay",
    "CollapseAlarm",
    "raise_swap_probability",
    "reference_bands",
    "replay_alarm",
]
