"""One evaluation's summary (:class:`EvalSummary`, what the closed-loop callback logs and writes to ``summary.json``)
and its point on the curves (:class:`EvalPoint`), from counts and episode records."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from lightning_vrob._jsonio import to_json_value
from lightning_vrob.conditions import OFFICIAL_CONDITIONS, SHIFT_AXES
from lightning_vrob.metrics.reliance import (
    DEFAULT_SUFFICIENT_RATIO,
    REGIME_CODES,
    collapse_index,
    collapse_index_interval,
    regime,
)
from lightning_vrob.metrics.success import (
    POOLED,
    SuccessStat,
    as_records,
    paired_blackout_successes,
    success_stats,
)

Interval = tuple[float, float]

_REQUIRED = ("rates", "suite_n", "counts")


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def _pair(iv: Any) -> Interval:
    lo, hi = iv
    return _nan(lo), _nan(hi)


@dataclasses.dataclass(frozen=True)
class EvalPoint:
    """One evaluation on the curves (an entry of ``ClosedLoopEvalCallback.history``, drawn by ``plot_curves``).

    Attributes:
        step: the evaluated global step.
        epoch: the evaluated epoch.
        rates: pooled success rate per condition (nan: nothing completed).
        intervals: its 95 % Wilson interval per condition.
        n: completed episodes per condition.
        collapse_index: the collapse index (None when not measured), with its interval
            ``collapse_index_interval`` and the ``regime`` name.
    """

    step: int
    epoch: int
    rates: Mapping[str, float]
    intervals: Mapping[str, Interval]
    n: Mapping[str, int]
    collapse_index: float | None = None
    collapse_index_interval: Interval | None = None
    regime: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict (non-finite numbers as None): the checkpoint's history entry and ``plot_curves``'
        entry format (``step``, ``epoch``, ``rates``, ``intervals``, ``n``, ``collapse_index``,
        ``collapse_index_interval``, ``regime``)."""
        return to_json_value({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalPoint:
        """From :meth:`to_dict` (missing keys read as empty / None, so older checkpoints' entries load).

        Raises:
            ValueError: ``step`` is missing.
        """
        if "step" not in d:
            raise ValueError(f"history entry: expected a 'step', got keys {sorted(d)}")
        ci, iv = d.get("collapse_index"), d.get("collapse_index_interval")
        return cls(
            step=int(d["step"]),
            epoch=int(d.get("epoch") or 0),
            rates={str(k): _nan(v) for k, v in (d.get("rates") or {}).items()},
            intervals={str(k): _pair(v) for k, v in (d.get("intervals") or {}).items()},
            n={str(k): int(v) for k, v in (d.get("n") or {}).items()},
            collapse_index=None if ci is None else float(ci),
            collapse_index_interval=None if iv is None else _pair(iv),
            regime=d.get("regime"),
        )


@dataclasses.dataclass(frozen=True)
class EvalSummary:
    """One evaluation: success per condition (pooled and per suite), the shift Total, collapse index and regime.

    Every number comes from the :class:`~lightning_vrob.metrics.SuccessStat` counts (completed episodes only; a
    condition with none has rate nan and is listed in :attr:`no_completed`). :meth:`to_dict` / :meth:`to_json`
    write the closed-loop callback's ``summary.json`` layout, :meth:`from_dict` / :meth:`from_json` read it back.

    Attributes:
        stats: pooled over suites, per condition (in report order).
        suite_stats: ``condition -> suite -> stat`` (suites sorted; empty for a condition without episodes).
        collapse_index: :func:`~lightning_vrob.metrics.collapse_index` of the pooled rates; None unless clean and
            both black-outs have completed episodes.
        collapse_index_interval: its 95 % paired bootstrap interval over episodes (None without episode records).
        collapse_index_n: the episodes paired for the interval.
        regime: :func:`~lightning_vrob.metrics.regime` name (None with no collapse index).
        step: the evaluated global step (the callback sets it).
        epoch: the evaluated epoch (the callback sets it).
        mesh_detail: the render detail evaluated at (the callback sets it).
        seconds: the evaluation's wall time (the callback sets it).
    """

    stats: Mapping[str, SuccessStat]
    suite_stats: Mapping[str, Mapping[str, SuccessStat]]
    collapse_index: float | None = None
    collapse_index_interval: Interval | None = None
    collapse_index_n: int | None = None
    regime: str | None = None
    step: int | None = None
    epoch: int | None = None
    mesh_detail: str | None = None
    seconds: float | None = None

    @property
    def conditions(self) -> list[str]:
        """The conditions, in report order."""
        return list(self.stats)

    @property
    def rates(self) -> dict[str, float]:
        """Pooled success rate per condition (nan: nothing completed)."""
        return {c: st.rate for c, st in self.stats.items()}

    @property
    def intervals(self) -> dict[str, Interval]:
        """Pooled 95 % Wilson interval per condition."""
        return {c: st.interval for c, st in self.stats.items()}

    @property
    def shift_total(self) -> SuccessStat | None:
        """Pooled over every rollout of the env-shift conditions (the paper's Total); None without a shift axis."""
        shifts = [st for c, st in self.stats.items() if c in SHIFT_AXES]
        return sum(shifts, SuccessStat()) if shifts else None

    @property
    def liberoplus_total(self) -> SuccessStat | None:
        """Pooled over every rollout of LIBERO-Plus's official variants (the benchmark's own Total); None without
        one. Kept apart from :attr:`shift_total`, whose shifts are the library's runtime approximations."""
        official = [st for c, st in self.stats.items() if c in OFFICIAL_CONDITIONS]
        return sum(official, SuccessStat()) if official else None

    @property
    def crashed(self) -> int:
        """Crashed episodes over every condition."""
        return sum(st.crashed for st in self.stats.values())

    @property
    def no_completed(self) -> list[str]:
        """Conditions without a completed episode (their rate is nan)."""
        return [c for c, st in self.stats.items() if st.completed == 0]

    @property
    def regime_code(self) -> int | None:
        """:data:`~lightning_vrob.metrics.REGIME_CODES` of :attr:`regime` (what ``val/view/regime`` logs)."""
        return None if self.regime is None else REGIME_CODES[self.regime]

    def point(self) -> EvalPoint:
        """This evaluation on the curves.

        Raises:
            ValueError: :attr:`step` or :attr:`epoch` is not set.
        """
        if self.step is None or self.epoch is None:
            raise ValueError(f"step, epoch: expected the evaluated step and epoch, got {self.step!r}, {self.epoch!r}")
        n = {c: st.completed for c, st in self.stats.items()}
        return EvalPoint(self.step, self.epoch, self.rates, self.intervals, n, self.collapse_index,
                         self.collapse_index_interval, self.regime)  # fmt: skip

    # ------------------------------------------------------------------------------------------- JSON layout
    def to_dict(self) -> dict[str, Any]:
        """The ``summary.json`` layout (JSON-ready: intervals as lists, nan as None): ``step``, ``epoch`` (when
        set), ``rates``/``intervals``/``n`` (pooled), ``suite_rates``/``suite_intervals``/``suite_n``, ``counts``
        (``"<cond>/<suite>" -> successes, episodes, crashed, completed``), ``crashed``, ``no_completed``;
        ``shift_total``/``shift_total_interval``/``shift_total_n`` with a shift axis; ``collapse_index``/
        ``collapse_index_interval``/``collapse_index_n``/``regime``/``regime_code`` when measured; ``mesh_detail``
        and ``seconds`` (when set)."""
        st, by_suite = self.stats, self.suite_stats
        out: dict[str, Any] = {k: v for k, v in (("step", self.step), ("epoch", self.epoch)) if v is not None}
        out |= {
            "rates": self.rates,
            "intervals": self.intervals,
            "n": {c: s.completed for c, s in st.items()},
            "suite_rates": {c: {s: x.rate for s, x in by_suite[c].items()} for c in st},
            "suite_intervals": {c: {s: x.interval for s, x in by_suite[c].items()} for c in st},
            "suite_n": {c: {s: x.completed for s, x in by_suite[c].items()} for c in st},
            "counts": {
                f"{c}/{s}": {
                    "successes": x.successes,
                    "episodes": x.episodes,
                    "crashed": x.crashed,
                    "completed": x.completed,
                }
                for c in st
                for s, x in by_suite[c].items()
            },  # fmt: skip
            "crashed": self.crashed,
            "no_completed": self.no_completed,
        }
        total = self.shift_total
        if total is not None:
            out |= {"shift_total": total.rate, "shift_total_interval": total.interval, "shift_total_n": total.completed}
        plus = self.liberoplus_total
        if plus is not None:
            out |= {"liberoplus_total": plus.rate, "liberoplus_total_interval": plus.interval,
                    "liberoplus_total_n": plus.completed}  # fmt: skip
        if self.collapse_index is not None:
            out["collapse_index"] = self.collapse_index
            if self.collapse_index_interval is not None:
                out["collapse_index_interval"] = self.collapse_index_interval
                out["collapse_index_n"] = self.collapse_index_n
            out |= {"regime": self.regime, "regime_code": self.regime_code}
        out |= {k: v for k, v in (("mesh_detail", self.mesh_detail), ("seconds", self.seconds)) if v is not None}
        return to_json_value(out)

    def to_json(self) -> str:
        """The text of ``summary.json`` (:meth:`to_dict`, indented)."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalSummary:
        """Read :meth:`to_dict`'s layout back (the stats from ``counts``; rates and intervals are derived from them).

        Raises:
            ValueError: a key the stats need (``rates``, ``suite_n``, ``counts``) is missing, or a count is.
        """
        missing = [k for k in _REQUIRED if not isinstance(d.get(k), Mapping)]
        if missing:
            raise ValueError(f"summary: expected the keys {list(_REQUIRED)} of summary.json, missing {missing}")
        suite_stats: dict[str, dict[str, SuccessStat]] = {}
        for c in d["rates"]:
            suite_stats[c] = {}
            for s in d["suite_n"].get(c) or {}:
                cell = d["counts"].get(f"{c}/{s}")
                if not isinstance(cell, Mapping) or not {"successes", "episodes", "crashed"} <= set(cell):
                    raise ValueError(
                        f"summary: expected counts['{c}/{s}'] with successes, episodes and crashed, got {cell!r}"
                    )
                suite_stats[c][s] = SuccessStat.from_counts(cell["successes"], cell["episodes"], cell["crashed"])
        ci, iv, ci_n = d.get("collapse_index"), d.get("collapse_index_interval"), d.get("collapse_index_n")
        return cls(
            stats={c: sum(by.values(), SuccessStat()) for c, by in suite_stats.items()},
            suite_stats=suite_stats,
            collapse_index=None if ci is None else float(ci),
            collapse_index_interval=None if iv is None else _pair(iv),
            collapse_index_n=None if ci_n is None else int(ci_n),
            regime=d.get("regime"),
            step=None if d.get("step") is None else int(d["step"]),
            epoch=None if d.get("epoch") is None else int(d["epoch"]),
            mesh_detail=d.get("mesh_detail"),
            seconds=None if d.get("seconds") is None else float(d["seconds"]),
        )

    @classmethod
    def from_json(cls, text: str) -> EvalSummary:
        """Read ``summary.json``'s text (:meth:`to_json`).

        Raises:
            ValueError: not a JSON object, or as :meth:`from_dict`.
        """
        obj = json.loads(text)
        if not isinstance(obj, Mapping):
            raise ValueError(f"summary: expected a JSON object, got {type(obj).__name__}")
        return cls.from_dict(obj)


def summarize_evaluation(
    results_or_counts: Any,
    records: Iterable[Any] | None = None,
    *,
    conditions: Sequence[str] | None = None,
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
) -> EvalSummary:
    """One evaluation's :class:`EvalSummary`: stats per condition (pooled, per suite), collapse index, interval, regime.

    Rates count completed episodes only (:class:`~lightning_vrob.metrics.SuccessStat`); a condition with no
    completed episode has rate nan and is listed in :attr:`EvalSummary.no_completed`.

    Args:
        results_or_counts: episode results or :func:`~lightning_vrob.metrics.success_counts` output.
        records: the per-episode results for the collapse-index interval (paired by episode); None: the
            results themselves when ``results_or_counts`` is not a counts mapping, else no interval.
        conditions: conditions to report, in this order (default: every condition present, sorted).
        sufficient_ratio: threshold of :func:`~lightning_vrob.metrics.regime`.

    Example:
        >>> rs = [{"suite": "a", "condition": c, "task_id": 0, "seed": 0, "success": c != "blackout_wrist"}
        ...       for c in ("clean", "blackout_third", "blackout_wrist")]
        >>> s = summarize_evaluation(rs)
        >>> s.rates["blackout_wrist"], s.collapse_index, s.regime, s.collapse_index_n
        (0.0, 1.0, 'wrist_dominant', 1)
    """
    if records is None and not isinstance(results_or_counts, Mapping):
        results_or_counts = records = as_records(results_or_counts)
    stats = success_stats(results_or_counts)
    conds = list(conditions) if conditions is not None else sorted(stats)
    stats = {c: stats.get(c, {POOLED: SuccessStat()}) for c in conds}
    pooled = {c: stats[c][POOLED] for c in conds}
    out = EvalSummary(pooled, {c: {s: st for s, st in stats[c].items() if s != POOLED} for c in conds})
    rates = out.rates
    if not all(c in rates and math.isfinite(rates[c]) for c in ("clean", "blackout_third", "blackout_wrist")):
        return out
    c, t, w = rates["clean"], rates["blackout_third"], rates["blackout_wrist"]
    interval = n = None
    if records is not None:
        paired = paired_blackout_successes(records)
        interval, n = collapse_index_interval(*paired), len(paired[0])
    return dataclasses.replace(
        out,
        collapse_index=collapse_index(c, t, w),
        collapse_index_interval=interval,
        collapse_index_n=n,
        regime=regime(c, t, w, sufficient_ratio=sufficient_ratio),
    )
