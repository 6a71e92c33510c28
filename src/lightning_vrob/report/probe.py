"""Does the offline probe predict what rollouts show? Probe metrics against the closed-loop reliance.

For every checkpoint of every run that has rollouts under clean and both black-outs, the closed-loop
reliance is ``(S(blackout_wrist) - S(blackout_third)) / S(clean)`` (``-collapse_index``: positive when the
policy needs the third-person view more, the direction in which ``grad_share_third`` and the per-view loss
shares grow), and the probe metrics are the values the run's CSV log holds for the same validation
(:meth:`~lightning_vrob.report.loading.RunData.metric_at`). :func:`probe_rollout_correlation` gives the
Spearman rank correlation of each probe metric with the reliance over all those checkpoints, with a 95 %
interval and n.

Black-out reliance is 0 whenever a policy fails without either view, which leaves a correlation little to rank.
The other removals give a second closed-loop reading where they were evaluated (in the study, the final
checkpoints): ``reliance_gray``, ``reliance_swap`` (substitution) and ``reliance_blur_<k>`` =
``(S(x_wrist) - S(x_third)) / S(clean)`` of the corresponding pair (:data:`GRADED_RELIANCE`), correlated by
:func:`graded_probe_correlation`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import pandas as pd

from lightning_vrob.conditions import DEFAULT_BLUR_STRENGTHS, format_strength
from lightning_vrob.metrics import collapse_index
from lightning_vrob.report.cells import collapse_cell, pooled_cell
from lightning_vrob.report.loading import RunData

__all__ = [
    "GRADED_RELIANCE",
    "PROBE_METRICS",
    "graded_probe_correlation",
    "probe_rollout_correlation",
    "probe_rollout_points",
    "spearman_interval",
]

PROBE_METRICS: tuple[str, ...] = (
    "val/probe/grad_share_third",
    "val/probe/blackout_share_third",
    "val/probe/d_mean",
)
"""Offline probe metrics compared with the closed-loop reliance (those a run did not log are skipped)."""

GRADED_RELIANCE: dict[str, tuple[str, str]] = {
    "reliance_gray": ("gray_wrist", "gray_third"),
    "reliance_swap": ("swap_wrist", "swap_third"),  # substitution: the in-distribution removal
    **{
        f"reliance_blur_{format_strength(k)}": (f"blur_wrist_{format_strength(k)}", f"blur_third_{format_strength(k)}")
        for k in DEFAULT_BLUR_STRENGTHS
        if k > 0
    },
}
"""Graded closed-loop reliance columns of :func:`probe_rollout_points`: ``name -> (wrist-side condition,
third-side condition)``, read as ``(S(wrist-side) - S(third-side)) / S(clean)`` (positive: corrupting the third
view costs more), the black-out reliance's sign."""

_POINT_COLUMNS = (
    "run",
    "step",
    "clean",
    "blackout_third",
    "blackout_wrist",
    "n",
    "reliance",
    "reliance_lo",
    "reliance_hi",
)


def probe_rollout_points(
    runs: Sequence[RunData],
    metrics: Sequence[str] = PROBE_METRICS,
    *,
    resamples: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """One row per checkpoint of every run: black-out success rates, the closed-loop reliance, probe metrics.

    A checkpoint enters when the run has rollouts at it under ``clean``, ``blackout_third`` and
    ``blackout_wrist`` and ``S(clean) > 0`` (the reliance is undefined at zero clean success; such checkpoints
    are counted in ``df.attrs["skipped"]``). Probe values missing from the CSV log are nan. A checkpoint two
    runs share (an SFT->X run starts from its SFT parent's checkpoint, and a study may give it the parent's
    evaluation) enters once: a row whose rates and ``n`` equal an earlier row's and whose every probe value (all
    logged) agrees with it to float32 precision (relative 1e-6: one run may have logged the value in float32,
    the other in float64) is left out and named in ``df.attrs["shared"]`` (``"<run>@<step> = <run>@<step>"``),
    since counting it twice would give the correlation a point it does not have.

    Args:
        runs: loaded runs.
        metrics: probe metric names (CSV columns).
        resamples: bootstrap resamples of the reliance interval.
        seed: bootstrap seed.

    Returns:
        Columns ``run, step, clean, blackout_third, blackout_wrist, n, reliance, reliance_lo, reliance_hi``, the
        :data:`GRADED_RELIANCE` columns (nan where the checkpoint lacks either condition of the pair) and one per
        metric; rates are fractions, ``n`` the episodes paired under the three conditions, the interval the
        paired bootstrap of :func:`lightning_vrob.metrics.collapse_index_interval` (negated).
    """
    rows: list[dict[str, Any]] = []
    skipped: list[str] = []
    shared: list[str] = []
    seen: list[tuple[tuple[float, ...], list[float], str]] = []  # (rates and n, probe values, "<run>@<step>")
    for run in runs:
        for step in run.steps:
            df, _ = run.select(step)
            rates = {c: pooled_cell(df, [c]).rate for c in ("clean", "blackout_third", "blackout_wrist")}
            if not all(math.isfinite(v) for v in rates.values()):
                continue
            if rates["clean"] <= 0:
                skipped.append(f"{run.name}@{step}")
                continue
            ci = collapse_cell(df, resamples=resamples, seed=seed)
            row: dict[str, Any] = {"run": run.name, "step": int(step), **rates, "n": ci.n}
            row.update(reliance=-ci.value, reliance_lo=-ci.hi, reliance_hi=-ci.lo)
            for name, (wrist_side, third_side) in GRADED_RELIANCE.items():
                w, t = pooled_cell(df, [wrist_side]).rate, pooled_cell(df, [third_side]).rate
                finite = math.isfinite(w) and math.isfinite(t)  # the pair read as black-outs (one formula owner)
                row[name] = -collapse_index(rates["clean"], t, w) if finite else math.nan
            row.update({m: run.metric_at(m, int(step)) for m in metrics})
            probe = [float(row[m]) for m in metrics]
            if probe and all(math.isfinite(v) for v in probe):
                counts = (*rates.values(), float(ci.n))
                same = next((name for c, v, name in seen if c == counts and _agree(v, probe)), None)
                if same is not None:
                    shared.append(f"{run.name}@{step} = {same}")
                    continue
                seen.append((counts, probe, f"{run.name}@{step}"))
            rows.append(row)
    out = pd.DataFrame(rows, columns=[*_POINT_COLUMNS, *GRADED_RELIANCE, *metrics])
    out.attrs = {"skipped": skipped, "shared": shared}
    return out


def _agree(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether two checkpoints' probe values are the same numbers to float32 precision."""
    return all(math.isclose(x, y, rel_tol=1e-6, abs_tol=1e-12) for x, y in zip(a, b, strict=True))


def spearman_interval(x: Sequence[float], y: Sequence[float], confidence: float = 0.95) -> dict[str, float]:
    """Spearman's rank correlation with a Fisher-z confidence interval.

    ``rho`` and its p-value come from :func:`scipy.stats.spearmanr`; scipy gives no interval for it, so the
    interval is ``tanh(atanh(rho) +- z * se)`` with the Bonett-Wright (2000) standard error
    ``se = sqrt((1 + rho^2 / 2) / (n - 3))`` (needs ``n >= 4``; ``|rho| = 1`` is shrunk by 1e-12 so the
    interval stays finite, and then degenerates to about ``[1, 1]``: a perfect ranking leaves the method no
    spread to work with, read ``n`` beside it). Pairs with a nan are dropped first.

    Returns:
        ``{"rho", "lo", "hi", "n", "p_value"}``; nan where ``n < 3`` or a side is constant (no ranking).

    Raises:
        ValueError: ``x`` and ``y`` differ in length, or ``confidence`` is outside (0, 1).

    Example:
        >>> r = spearman_interval([1, 2, 3, 4, 5, 6], [2, 1, 4, 3, 6, 5])
        >>> round(r["rho"], 3), r["n"], round(r["lo"], 2), round(r["hi"], 2)
        (0.829, 6.0, -0.13, 0.99)
    """
    if len(x) != len(y):
        raise ValueError(f"x, y: expected sequences of equal length, got {len(x)} and {len(y)}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    pairs = [(float(a), float(b)) for a, b in zip(x, y, strict=True) if math.isfinite(a) and math.isfinite(b)]
    n = len(pairs)
    out = {"rho": math.nan, "lo": math.nan, "hi": math.nan, "n": float(n), "p_value": math.nan}
    if n < 3 or len({a for a, _ in pairs}) < 2 or len({b for _, b in pairs}) < 2:
        return out
    from scipy.stats import norm, spearmanr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns on small n; the interval says how little n supports
        res = spearmanr([a for a, _ in pairs], [b for _, b in pairs])
    rho = float(res.statistic)
    out.update(rho=rho, p_value=float(res.pvalue))
    if n >= 4:
        r = max(min(rho, 1 - 1e-12), -1 + 1e-12)
        half = float(norm.ppf(0.5 + confidence / 2)) * math.sqrt((1 + r * r / 2) / (n - 3))
        out.update(lo=math.tanh(math.atanh(r) - half), hi=math.tanh(math.atanh(r) + half))
    return out


def probe_rollout_correlation(
    points: pd.DataFrame,
    metrics: Sequence[str] | None = None,
    confidence: float = 0.95,
    *,
    reliance: str = "reliance",
) -> pd.DataFrame:
    """Spearman rank correlation of each probe metric with the closed-loop reliance over all checkpoints.

    Args:
        points: :func:`probe_rollout_points` output (all runs' checkpoints together).
        metrics: the metrics to correlate (None: every metric column of ``points``).
        confidence: of the interval.
        reliance: the closed-loop column (``"reliance"``: black-outs; or a :data:`GRADED_RELIANCE` name).

    Returns:
        Indexed by metric: ``rho``, ``lo``, ``hi``, ``n`` (checkpoints with both values), ``p_value``
        (:func:`spearman_interval`). Metrics with no value anywhere are left out.

    Raises:
        ValueError: ``reliance`` is not a reliance column of ``points``.
    """
    if reliance not in ("reliance", *GRADED_RELIANCE) or reliance not in points.columns:
        raise ValueError(f"reliance: expected 'reliance' or one of {list(GRADED_RELIANCE)}, got {reliance!r}")
    fixed = {*_POINT_COLUMNS, *GRADED_RELIANCE}
    names = [c for c in points.columns if c not in fixed] if metrics is None else list(metrics)
    rows = {}
    for m in names:
        if m not in points.columns or points[m].isna().all():
            continue
        rows[m] = spearman_interval(points[m].tolist(), points[reliance].tolist(), confidence)
    out = pd.DataFrame.from_dict(rows, orient="index", columns=["rho", "lo", "hi", "n", "p_value"])
    out.index.name = "metric"
    return out


def graded_probe_correlation(
    points: pd.DataFrame, metrics: Sequence[str] | None = None, confidence: float = 0.95
) -> pd.DataFrame:
    """:func:`probe_rollout_correlation` against every graded reliance column that has values.

    Returns:
        Indexed by ``(reliance, metric)``: ``rho``, ``lo``, ``hi``, ``n``, ``p_value``; empty when no checkpoint
        has a graded pair.
    """
    parts = {}
    for name in GRADED_RELIANCE:
        if name in points.columns and points[name].notna().any():
            parts[name] = probe_rollout_correlation(points, metrics, confidence, reliance=name)
    if not parts:
        empty = pd.DataFrame(columns=["rho", "lo", "hi", "n", "p_value"], dtype=float)
        empty.index = pd.MultiIndex.from_tuples([], names=["reliance", "metric"])
        return empty
    return pd.concat(parts, names=["reliance", "metric"])
