"""Metrics for multi-view view-reliance diagnostics.

Closed-loop quantities (from rollouts):

- episodes are :class:`EpisodeRecord` objects: every function here that takes episode results (``EpisodeResult``
  objects, dicts, JSONL lines) reads each one once into a record (:meth:`EpisodeRecord.coerce`, errors name the
  missing field); one evaluation's numbers are an :class:`EvalSummary` (:func:`summarize_evaluation`; the layout of
  the closed-loop ``summary.json`` is its :meth:`EvalSummary.to_json`), a point of its curves an :class:`EvalPoint`;
- success rates over *completed* episodes (an episode recorded with an ``error`` has no outcome: it is
  counted as crashed and left out of the rate), pooled per condition, per suite, and :func:`pooled_stat` /
  :func:`pooled_total` (the paper's "Total": pooled over all evaluated rollouts, **not** an average of per-axis
  rates), each with its episode count and 95 % Wilson interval (:class:`SuccessStat`, :func:`success_stats`:
  the one aggregation path, used by the closed-loop callback, the runner's summary and the report);
- the reliance map (success under third-side corruption vs wrist-side corruption);
- :func:`collapse_index` ``= (S(blackout_third) - S(blackout_wrist)) / max(S(clean), eps)``:
  ``+1`` wrist-dominant collapse, ``-1`` third-dominant collapse, near ``0`` balanced;
- :func:`regime`, one of :data:`REGIMES` (``both_needed | wrist_dominant | third_dominant |
  either_sufficient``). Lightning loggers take numbers only, so it is logged as ``val/view/regime`` with
  the code :data:`REGIME_CODES` (``0 both_needed, 1 wrist_dominant, 2 third_dominant, 3 either_sufficient``);
- uncertainty: :func:`wilson_interval`, :func:`collapse_index_interval` (paired bootstrap over episodes,
  paired by :func:`paired_blackout_successes`), :func:`mcnemar_exact` (two policies on the same episodes),
  :func:`clustered_paired_test` (the same when episodes share start states, e.g. LIBERO-Plus Total),
  :func:`across_seeds_test` (two training procedures over seeds: one paired difference per seed).

Offline quantities (from the probe set, paper Appendix C): :func:`paired_stats` of the per-view
one-step-attack loss increases (mean difference, paired t-statistic, fraction third > wrist), computed
from per-sample values or, for a distributed reduction, from sums (:func:`paired_stats_from_sums`).

Distributed reduction: every rank counts its own shard's episodes; counts are *sums*, so they reduce
exactly with a sum all-reduce. :class:`SuccessRate` is the torchmetrics form (``dist_reduce_fx="sum"``
states) for use inside a LightningModule; the callbacks stack all their counters into one tensor and
reduce it with a single ``trainer.strategy.reduce(..., reduce_op="sum")``.

Submodules: :mod:`~lightning_vrob.metrics.success` (episode records, counting and intervals),
:mod:`~lightning_vrob.metrics.reliance` (naming, collapse index, regime, map), :mod:`~lightning_vrob.metrics.paired`
(paired statistics and tests), :mod:`~lightning_vrob.metrics.summary` (one evaluation's summary:
:class:`EvalSummary`, :class:`EvalPoint`, :func:`summarize_evaluation`).
"""

from __future__ import annotations

from lightning_vrob.conditions import DEFAULT_BLUR_STRENGTHS, SHIFT_AXES  # re-exports (older import path)
from lightning_vrob.metrics.paired import (
    PairedStats,
    across_seeds_test,
    clustered_paired_test,
    mcnemar_exact,
    paired_stats,
    paired_stats_from_sums,
    paired_sums,
    paired_t_statistic,
)
from lightning_vrob.metrics.reliance import (
    DEFAULT_SUFFICIENT_RATIO,
    REGIME_CODES,
    REGIMES,
    collapse_index,
    collapse_index_interval,
    intervention_conditions,
    parse_condition,
    regime,
    regime_code,
    regime_name,
    reliance_map,
    rollout_metric_name,
)
from lightning_vrob.metrics.success import (
    POOLED,
    EpisodeRecord,
    SuccessRate,
    SuccessStat,
    as_records,
    episode_crashed,
    episode_record,
    episode_success,
    paired_blackout_successes,
    pooled_stat,
    pooled_total,
    success_counts,
    success_rates,
    success_stats,
    wilson_interval,
)
from lightning_vrob.metrics.summary import EvalPoint, EvalSummary, summarize_evaluation

__all__ = [
    "DEFAULT_BLUR_STRENGTHS",
    "DEFAULT_SUFFICIENT_RATIO",
    "POOLED",
    "REGIMES",
    "REGIME_CODES",
    "SHIFT_AXES",
    "EpisodeRecord",
    "EvalPoint",
    "EvalSummary",
    "PairedStats",
    "SuccessRate",
    "SuccessStat",
    "across_seeds_test",
    "as_records",
    "clustered_paired_test",
    "collapse_index",
    "collapse_index_interval",
    "episode_crashed",
    "episode_record",
    "episode_success",
    "intervention_conditions",
    "mcnemar_exact",
    "paired_blackout_successes",
    "paired_stats",
    "paired_stats_from_sums",
    "paired_sums",
    "paired_t_statistic",
    "parse_condition",
    "pooled_stat",
    "pooled_total",
    "regime",
    "regime_code",
    "regime_name",
    "reliance_map",
    "rollout_metric_name",
    "success_counts",
    "success_rates",
    "success_stats",
    "summarize_evaluation",
    "wilson_interval",
]
