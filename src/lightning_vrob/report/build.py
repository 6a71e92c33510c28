"""All of a report at once: :func:`build_tables`, the Markdown (:func:`render_markdown`) and the files
(:func:`write_report`)."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from lightning_vrob.metrics import DEFAULT_SUFFICIENT_RATIO
from lightning_vrob.plots import plot_curves, plot_probe_scatter, plot_reliance_map, plot_success_profile
from lightning_vrob.report.curves import curve_keys, histories, reliance_inputs
from lightning_vrob.report.loading import RunData
from lightning_vrob.report.markdown import to_markdown
from lightning_vrob.report.probe import (
    PROBE_METRICS,
    graded_probe_correlation,
    probe_rollout_correlation,
    probe_rollout_points,
)
from lightning_vrob.report.tables import (
    across_seeds_table,
    clustered_table,
    delta_table,
    intervention_table,
    mcnemar_table,
    placement_table,
    success_table,
)

__all__ = ["ReportTables", "build_tables", "render_markdown", "write_report"]


@dataclasses.dataclass
class ReportTables:
    """The tables of one report (see :mod:`lightning_vrob.report.tables` and :mod:`lightning_vrob.report.probe`).

    Attributes:
        success: Table 1 (:func:`~lightning_vrob.report.tables.success_table`).
        interventions: Table 3 (:func:`~lightning_vrob.report.tables.intervention_table`; empty without view
            interventions).
        placement: Table 7 (:func:`~lightning_vrob.report.tables.placement_table`; empty without rollouts).
        probe_points: checkpoints with probe metrics and closed-loop reliance
            (:func:`~lightning_vrob.report.probe.probe_rollout_points`).
        probe_correlation: :func:`~lightning_vrob.report.probe.probe_rollout_correlation` of ``probe_points``.
        probe_graded: the same against the graded (gray, blur) reliance columns
            (:func:`~lightning_vrob.report.probe.graded_probe_correlation`; empty without graded rollouts).
        baseline: the baseline run name, or None.
        deltas: Table 1 minus the baseline (with ``baseline``).
        pvalues: exact McNemar p-values of Table 1's columns against the baseline (with ``baseline``).
        clustered: Total against the baseline with start states as the unit
            (:func:`~lightning_vrob.report.tables.clustered_table`, with ``baseline``).
        intervention_deltas: Table 3 minus the baseline.
        intervention_pvalues: McNemar p-values of Table 3's success columns.
        seeds: each method against its baseline over training seeds
            (:func:`~lightning_vrob.report.tables.across_seeds_table`, with ``across_seeds``).
        notes: what loading skipped or assumed, per run.
        official: Table 1 on LIBERO-Plus's official variants (``success_table(..., official=True)``; None when no
            run has ``liberoplus_<axis>`` episodes). Its axes are the benchmark's tasks, not the runtime shifts of
            :attr:`success`.
    """

    success: pd.DataFrame
    interventions: pd.DataFrame
    placement: pd.DataFrame
    probe_points: pd.DataFrame
    probe_correlation: pd.DataFrame
    probe_graded: pd.DataFrame = dataclasses.field(default_factory=pd.DataFrame)
    baseline: str | None = None
    deltas: pd.DataFrame | None = None
    pvalues: pd.DataFrame | None = None
    clustered: pd.DataFrame | None = None
    intervention_deltas: pd.DataFrame | None = None
    intervention_pvalues: pd.DataFrame | None = None
    seeds: pd.DataFrame | None = None
    notes: list[str] = dataclasses.field(default_factory=list)
    official: pd.DataFrame | None = None

    def markdown(self) -> str:
        """The report as Markdown: every table with its footnote, then the notes."""
        b = self.baseline
        sections: list[tuple[str, pd.DataFrame | None]] = [
            ("## Success rates (%)", self.success),
            ("## Success rates (%) on LIBERO-Plus's official variants", self.official),
            (f"## Δ vs {b} (pp)", self.deltas),
            (f"## Paired tests vs {b} (exact McNemar p)", self.pvalues),
            (f"## Total vs {b}, start states as the unit", self.clustered),
            ("## Over training seeds, each run vs its own seed's baseline", self.seeds),
            ("## View interventions", self.interventions if not self.interventions.empty else None),
            (f"## View interventions, Δ vs {b} (pp)", self.intervention_deltas),
            (f"## View interventions, paired tests vs {b} (exact McNemar p)", self.intervention_pvalues),
            ("## Attack placement", self.placement if not self.placement.empty else None),
            ("## Offline probe vs closed-loop reliance", _correlation_view(self)),
            ("## Offline probe vs graded closed-loop reliance", _correlation_view(self, graded=True)),
        ]
        parts = []
        for head, table in sections:
            if table is not None:
                parts += ["", head, "", to_markdown(table)]
        if self.notes:
            parts += ["", "## Notes", "", *(f"- {n}" for n in self.notes)]
        return "\n".join(parts[1:])


def _correlation_view(t: ReportTables, graded: bool = False) -> pd.DataFrame | None:
    """A correlation table as printed: rho with its interval and n in ``attrs``, and the p-value."""
    corr = t.probe_graded if graded else t.probe_correlation
    if corr.empty:
        return None
    out = corr[["rho", "p_value"]].copy()
    skipped = t.probe_points.attrs.get("skipped", [])
    runs = t.probe_points["run"].nunique()
    if graded:
        note = (
            "Spearman rank correlation between each probe metric and a graded closed-loop reliance, "
            "(S(x_wrist) - S(x_third)) / S(clean) for x = gray (the view replaced by its mean colour) or blur of "
            "strength k, over the checkpoints evaluated under that pair (the study: the final ones), [95 % "
            f"Fisher-z interval] and n checkpoints ({runs} run(s) with black-outs)."
        )
    else:
        note = (
            "Spearman rank correlation over all checkpoints of all runs between each probe metric (CSV log, same "
            "validation) and the closed-loop reliance (S(blackout_wrist) - S(blackout_third)) / S(clean), "
            f"[95 % Fisher-z interval] and n checkpoints ({runs} run(s))."
        )
    if skipped:
        note += f" Left out (S(clean) = 0): {', '.join(skipped)}."
    shared = t.probe_points.attrs.get("shared", [])
    if shared:
        note += f" Counted once (one checkpoint, two runs): {', '.join(shared)}."
    out.attrs = {
        "kind": "correlation",
        "note": note,
        "lo": {m: {"rho": corr.loc[m, "lo"]} for m in corr.index},
        "hi": {m: {"rho": corr.loc[m, "hi"]} for m in corr.index},
        "n": {m: {"rho": corr.loc[m, "n"]} for m in corr.index},
        "digits": {"rho": 2, "p_value": 3},
    }
    return out


def build_tables(
    runs: Sequence[RunData],
    *,
    baseline: str | None = None,
    step: int | None = None,
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
    at_views: Mapping[str, str] | None = None,
    probe_metrics: Sequence[str] = PROBE_METRICS,
    resamples: int = 2000,
    across_seeds: Mapping[str, Sequence[tuple[str, str]]] | None = None,
) -> ReportTables:
    """Every table of the report.

    Args:
        runs: loaded runs.
        baseline: run to compare against (deltas and exact McNemar p-values), e.g. the SFT run.
        step: checkpoint for Tables 1 and 3 (None: each run's latest); Table 7 and the probe comparison use
            every checkpoint.
        sufficient_ratio: of the regime.
        at_views: Table 7 tags, ``run -> attacked views`` (default: each run's ``config.json``).
        probe_metrics: CSV metrics compared with the closed-loop reliance.
        resamples: bootstrap resamples of the collapse-index intervals.
        across_seeds: ``method -> [(run, baseline), ...]``, one pair per training seed (e.g.
            ``{"sft_swap": [("sft_swap_s0", "sft_s0"), ("sft_swap_s1", "sft_s1")]}``): the over-seeds table.

    Raises:
        ValueError: ``runs`` is empty, ``baseline``, an ``at_views`` key or a run of ``across_seeds`` is not a
            run name, or ``step`` is missing in a run.
    """
    if not runs:
        raise ValueError("runs: expected at least one run, got none")
    names = [r.name for r in runs]
    if baseline is not None and baseline not in names:
        raise ValueError(f"baseline: no run named {baseline!r}; the runs are {names}")
    success = success_table(runs, step)
    inter = intervention_table(runs, step, sufficient_ratio, resamples=resamples)
    points = probe_rollout_points(runs, probe_metrics, resamples=resamples)
    out = ReportTables(
        success=success,
        interventions=inter,
        placement=placement_table(runs, at_views, sufficient_ratio=sufficient_ratio, resamples=resamples),
        probe_points=points,
        probe_correlation=probe_rollout_correlation(points, probe_metrics),
        probe_graded=graded_probe_correlation(points, probe_metrics),
        baseline=baseline,
        notes=[n for run in runs for n in run.notes],
    )
    if any(r.rollouts is not None and not r.rollouts.empty and r.rollouts["condition"].astype(str)
           .str.startswith("liberoplus_").any() for r in runs):  # fmt: skip
        out.official = success_table(runs, step, official=True)
    if across_seeds:
        out.seeds = across_seeds_table(runs, across_seeds, step)
    if baseline is not None:
        out.deltas = delta_table(success, baseline)
        out.pvalues = mcnemar_table(runs, baseline, step)
        out.clustered = clustered_table(runs, baseline, step)
        if not inter.empty:
            out.intervention_deltas = delta_table(inter, baseline)
            rate_cols = [c for c in inter.columns if c != "collapse_index" and not c.startswith("regime")]
            out.intervention_pvalues = mcnemar_table(runs, baseline, step, rate_cols)
    return out


def render_markdown(runs: Sequence[RunData], **options: Any) -> str:
    """The Markdown report: :meth:`ReportTables.markdown` of ``build_tables(runs, **options)``.

    Args:
        runs: loaded runs.
        **options: the keyword arguments of :func:`build_tables` (``baseline``, ``step``, ``sufficient_ratio``,
            ``at_views``, ``probe_metrics``, ``resamples``, ``across_seeds``).

    Raises:
        ValueError: as :func:`build_tables`.
    """
    return build_tables(runs, **options).markdown()


def _csv(table: pd.DataFrame) -> pd.DataFrame:
    """A table with its ``attrs`` as columns: ``step``, then ``n_<col>``, ``lo_<col>``, ``hi_<col>`` (and
    ``b01_``/``b10_`` of p-value tables) after the values."""
    out = table.copy()
    out.attrs = {}
    if "step" not in (table.index.names or []):
        out.insert(0, "step", pd.array([table.attrs.get("step", {}).get(r) for r in table.index], dtype="Int64"))
    for col in table.columns:
        for key in ("n", "lo", "hi", "crashed", "b01", "b10"):
            vals = [table.attrs.get(key, {}).get(r, {}).get(col) for r in table.index]
            if any(v is not None for v in vals):
                out[f"{key}_{col}"] = pd.array(vals, dtype="Int64" if key == "n" else "Float64")
    return out


def _file_name(run: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", run).strip("_") or "run"


def write_report(
    runs: Sequence[RunData], out_dir: str | Path, *, plots: bool = True, **options: Any
) -> dict[str, Path]:
    """Write the tables (Markdown + CSV) and the plots of ``runs`` into ``out_dir``.

    Files: ``table.md`` (every table and the notes); ``table.csv`` (Table 1: rates in %, ``step``,
    ``n_``/``lo_``/``hi_``/``crashed_<column>``); with ``baseline``: ``deltas.csv`` and ``pvalues.csv`` (exact
    McNemar, with ``n_``/``b01_``/``b10_``), ``clustered.csv`` (Total with start states as the unit: ``diff``
    in pp with ``lo_diff``/``hi_diff``, ``p_value``, ``clusters``, ``n``), and for Table 3 ``interventions_deltas.csv``,
    ``interventions_pvalues.csv``; with ``across_seeds``: ``seeds.csv`` (per method and cell: ``mean`` and
    ``pooled`` in pp with ``lo_``/``hi_``, ``p_seeds``, ``p_pooled``, ``up``, ``down``, ``per_run``);
    ``interventions.csv`` (Table 3) when any run has view interventions;
    ``placement.csv`` (Table 7); ``probe_rollout.csv`` and ``probe_correlation.csv`` when a checkpoint has both
    (``probe_correlation_graded.csv``: against the gray / blur reliance, where graded rollouts exist);
    plots unless ``plots=False``: ``reliance_map.png`` (all runs), ``maps/<run>.png`` (one per run with view
    interventions, Fig. 2 style), ``success_profile.png`` (Table 1 as bars with Wilson intervals, when a run has
    rollouts of its columns), ``curves.png`` (per checkpoint, interval bands), ``probe_scatter.png``.

    Args:
        runs: loaded runs.
        out_dir: output folder (created).
        plots: write the PNG plots.
        **options: the keyword arguments of :func:`build_tables`.

    Returns:
        ``{"table.md": path, ...}`` of the files written.

    Raises:
        ValueError: as :func:`build_tables`.
    """
    t = build_tables(runs, **options)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}

    def put(name: str, table: pd.DataFrame | None, raw: bool = False) -> None:
        if table is not None and not table.empty:
            (table if raw else _csv(table)).to_csv(out / name)
            written[name] = out / name

    (out / "table.md").write_text(t.markdown() + "\n", encoding="utf-8")
    written["table.md"] = out / "table.md"
    put("table.csv", t.success)
    if t.official is not None:
        put("table_official.csv", t.official)
    put("deltas.csv", t.deltas, raw=True)
    put("pvalues.csv", t.pvalues)
    put("clustered.csv", t.clustered)
    put("seeds.csv", t.seeds)
    put("interventions.csv", t.interventions)
    put("interventions_deltas.csv", t.intervention_deltas, raw=True)
    put("interventions_pvalues.csv", t.intervention_pvalues)
    put("placement.csv", t.placement)
    if not t.probe_points.empty:
        t.probe_points.to_csv(out / "probe_rollout.csv", index=False)
        written["probe_rollout.csv"] = out / "probe_rollout.csv"
    put("probe_correlation.csv", t.probe_correlation, raw=True)
    put("probe_correlation_graded.csv", t.probe_graded, raw=True)
    if plots:
        step, ratio = options.get("step"), options.get("sufficient_ratio", DEFAULT_SUFFICIENT_RATIO)
        written.update(_write_plots(runs, out, t, step, ratio))
    return written


def _write_plots(
    runs: Sequence[RunData], out: Path, t: ReportTables, step: int | None, sufficient_ratio: float
) -> dict[str, Path]:
    written: dict[str, Path] = {}
    rates, intervals = reliance_inputs(runs, step)
    try:
        written["reliance_map.png"] = plot_reliance_map(
            rates,
            out / "reliance_map.png",
            intervals=intervals,
            sufficient_ratio=sufficient_ratio,
            title="View reliance",
        )
    except ValueError:
        pass  # no run has a corruption pair: the map would be empty
    for run in runs:
        try:
            path = plot_reliance_map(
                rates[run.name],
                out / "maps" / f"{_file_name(run.name)}.png",
                intervals=intervals[run.name],
                sufficient_ratio=sufficient_ratio,
                title=f"{run.name} (step {run.select(step)[1]})",
            )
        except ValueError:
            continue
        written[f"maps/{path.name}"] = path
    success = t.success.drop(columns=[c for c in t.success.columns if t.success[c].isna().all()])
    if not success.empty and not success.isna().all(axis=None):
        # Table 1 in % with its Wilson intervals (attrs, in %) -> the plot's fractions
        rates = {str(r): {str(c): float(success.loc[r, c]) / 100 for c in success.columns} for r in success.index}
        lo, hi = t.success.attrs.get("lo", {}), t.success.attrs.get("hi", {})
        ivs = {
            str(r): {str(c): (lo[r][c] / 100, hi[r][c] / 100) for c in success.columns if c in lo.get(r, {})}
            for r in success.index
        }
        written["success_profile.png"] = plot_success_profile(
            rates, out / "success_profile.png", intervals=ivs, title="Success per LIBERO-Plus axis (Table 1)"
        )
    hist = histories(runs)
    if hist:
        written["curves.png"] = plot_curves(hist, out / "curves.png", keys=curve_keys(hist), title="Per checkpoint")
    if not t.probe_correlation.empty:
        corr = {m: t.probe_correlation.loc[m].to_dict() for m in t.probe_correlation.index}
        written["probe_scatter.png"] = plot_probe_scatter(
            t.probe_points.to_dict("records"),
            out / "probe_scatter.png",
            metrics=list(t.probe_correlation.index),
            correlations=corr,
        )
    return written
