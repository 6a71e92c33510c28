"""Table cells from episode rows: success rates with their Wilson interval and n, paired outcomes.

Every count goes through :mod:`lightning_vrob.metrics` (:func:`~lightning_vrob.metrics.success_counts` via
:func:`~lightning_vrob.metrics.success_stats` / :func:`~lightning_vrob.metrics.pooled_stat`, whose
:class:`~lightning_vrob.metrics.SuccessStat` carries the rate over completed episodes, its Wilson interval and
the crashed count; :func:`~lightning_vrob.metrics.paired_blackout_successes` and
:func:`~lightning_vrob.metrics.collapse_index_interval`; :func:`~lightning_vrob.metrics.mcnemar_exact`), so the
report counts exactly as the evaluation callback logs: an episode recorded with an ``error`` has no outcome,
is left out of the rate and is reported beside it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import pandas as pd

from lightning_vrob.metrics import (
    POOLED,
    EpisodeRecord,
    SuccessStat,
    clustered_paired_test,
    collapse_index,
    collapse_index_interval,
    mcnemar_exact,
    paired_blackout_successes,
    pooled_stat,
    success_stats,
)
from lightning_vrob.report.loading import EPISODE_KEY

__all__ = [
    "CLUSTER_KEY",
    "CollapseCell",
    "clustered_cell",
    "clustered_pairs",
    "collapse_cell",
    "condition_rates",
    "mcnemar_cell",
    "paired_runs",
    "pooled_cell",
]

CLUSTER_KEY: tuple[str, ...] = ("suite", "task_id", "init_state")
"""Fields of :data:`~lightning_vrob.report.loading.EPISODE_KEY` that name a start state: the episodes of one start
state under different conditions form a cluster in :func:`clustered_cell`."""


@dataclasses.dataclass(frozen=True)
class CollapseCell:
    """The collapse index of one evaluation with its paired-bootstrap interval.

    Attributes:
        value: :func:`lightning_vrob.metrics.collapse_index` of the pooled rates (nan when a rate is missing).
        lo: lower end of :func:`lightning_vrob.metrics.collapse_index_interval` over the paired episodes.
        hi: upper end.
        n: episodes completed under all three conditions (the bootstrap's sample).
    """

    value: float
    lo: float
    hi: float
    n: int


_FIELDS = ["suite", "task_id", "init_state", "seed", "severity", "condition", "success", "crashed"]


def _records(df: pd.DataFrame) -> list[EpisodeRecord]:
    """The rows as the episode records :mod:`lightning_vrob.metrics` counts (nan fields as None)."""
    if df.empty:
        return []
    sel = df[_FIELDS].astype(object)
    return [EpisodeRecord.from_dict(r, where="rollouts") for r in sel.where(sel.notna(), None).to_dict("records")]


def pooled_cell(df: pd.DataFrame, conditions: Sequence[str]) -> SuccessStat:
    """:class:`~lightning_vrob.metrics.SuccessStat` pooling every episode of ``conditions`` in ``df``.

    Example:
        >>> import pandas as pd
        >>> df = pd.DataFrame({"suite": ["a"] * 4, "task_id": 0, "init_state": [0, 1, 2, 0], "seed": 0,
        ...                    "severity": None, "condition": ["clean"] * 3 + ["camera"],
        ...                    "success": [True, True, False, True], "crashed": [False] * 4})
        >>> st = pooled_cell(df, ["clean"])
        >>> round(st.rate, 3), st.completed, round(st.lo, 3), round(st.hi, 3)
        (0.667, 3, 0.208, 0.939)
    """
    return pooled_stat(_records(df), list(conditions))


def condition_rates(df: pd.DataFrame) -> dict[str, float]:
    """``condition -> success rate`` (completed episodes, pooled over suites)."""
    return {str(c): st[POOLED].rate for c, st in success_stats(_records(df)).items()}


def collapse_cell(df: pd.DataFrame, *, resamples: int = 2000, seed: int = 0) -> CollapseCell:
    """The collapse index of one evaluation (pooled rates) and its paired-bootstrap interval (paired episodes)."""
    rates = [pooled_cell(df, [c]).rate for c in ("clean", "blackout_third", "blackout_wrist")]
    if not all(math.isfinite(r) for r in rates):
        return CollapseCell(math.nan, math.nan, math.nan, 0)
    c, t, w = paired_blackout_successes(_records(df))
    lo, hi = collapse_index_interval(c, t, w, resamples=resamples, seed=seed)
    return CollapseCell(collapse_index(*rates), lo, hi, len(c))


def _outcomes(df: pd.DataFrame, conditions: Sequence[str]) -> dict[Any, bool] | None:
    """``(condition, *episode key) -> success`` of the completed episodes of ``conditions``; None without keys."""
    sel = df[df["condition"].isin(list(conditions)) & ~df["crashed"].astype(bool)] if not df.empty else df
    if sel.empty:
        return {}
    fields = sel[["condition", *EPISODE_KEY]].astype(object)
    if fields[["task_id", "init_state", "seed"]].isna().any(axis=None):
        return None
    fields = fields.where(fields.notna(), None)  # nan != nan would keep equal episodes apart
    return dict(zip(fields.itertuples(index=False, name=None), sel["success"].astype(bool), strict=True))


def paired_runs(frames: Sequence[pd.DataFrame], conditions: Sequence[str]) -> tuple[list[list[bool]], list[Any]]:
    """Per-episode successes of several runs on their common completed episodes of ``conditions``, aligned.

    An episode is ``(condition, suite, task_id, init_state, seed, severity)``, so runs evaluated on one plan
    pair up episode by episode; episodes missing from (or crashed in) any run are left out.

    Returns:
        ``(outcomes, keys)``: one list of booleans per run and the episode keys in that order (both empty when
        the rows do not carry the episode fields).
    """
    maps = [_outcomes(df, conditions) for df in frames]
    if any(m is None for m in maps):
        return [[] for _ in frames], []
    order = sorted(set(maps[0]).intersection(*maps[1:]), key=repr)  # type: ignore[arg-type]
    return [[m[k] for k in order] for m in maps], order  # type: ignore[index]


def mcnemar_cell(run_df: pd.DataFrame, base_df: pd.DataFrame, conditions: Sequence[str]) -> dict[str, float]:
    """Exact McNemar test of a run against a baseline on their common episodes of ``conditions``.

    Returns:
        :func:`lightning_vrob.metrics.mcnemar_exact` of ``a`` = the run, ``b`` = the baseline:
        ``{"n", "b01", "b10", "p_value"}`` with ``b01`` the episodes the run failed and the baseline solved,
        ``b10`` the reverse; ``n`` 0 and the rest nan when no episode is common.
    """
    (a, b), keys = paired_runs([run_df, base_df], conditions)
    if not keys:
        return {"n": 0.0, "b01": math.nan, "b10": math.nan, "p_value": math.nan}
    return mcnemar_exact(a, b)


def clustered_pairs(
    run_df: pd.DataFrame, base_df: pd.DataFrame, conditions: Sequence[str]
) -> tuple[list[bool], list[bool], list[tuple[Any, ...]]]:
    """A run's and a baseline's successes on their common episodes of ``conditions``, each episode's start state.

    Returns:
        ``(run, baseline, clusters)``: aligned per-episode successes and the :data:`CLUSTER_KEY` values of each
        episode (all empty when no episode is common).
    """
    (a, b), keys = paired_runs([run_df, base_df], conditions)
    where = [1 + EPISODE_KEY.index(f) for f in CLUSTER_KEY]  # keys are (condition, *EPISODE_KEY)
    return a, b, [tuple(k[i] for i in where) for k in keys]


def clustered_cell(
    run_df: pd.DataFrame, base_df: pd.DataFrame, conditions: Sequence[str], *, resamples: int = 100_000, seed: int = 0
) -> dict[str, float]:
    """A run against a baseline on their common episodes of ``conditions``, start states as clusters.

    Returns:
        :func:`lightning_vrob.metrics.clustered_paired_test` of ``a`` = the run, ``b`` = the baseline, clusters
        :data:`CLUSTER_KEY` (:func:`clustered_pairs`): ``{"n", "clusters", "diff", "lo", "hi", "p_value"}``
        (rates as fractions); ``n`` 0 and the rest nan when no episode is common.
    """
    a, b, clusters = clustered_pairs(run_df, base_df, conditions)
    if not clusters:
        return {"n": 0.0, "clusters": 0.0, "diff": math.nan, "lo": math.nan, "hi": math.nan, "p_value": math.nan}
    return clustered_paired_test(a, b, clusters, resamples=resamples, seed=seed)
