"""Paper-style tables, intervals, paired tests and plots from logged runs (console script ``vrob-report``).

From one or more run directories (:mod:`lightning_vrob.report.loading` says what is read: the
``episodes.jsonl`` + ``summary.json`` of every closed-loop evaluation, the CSV logs, the recipe's
``config.json``) this builds what the paper reports, every success rate with its 95 % Wilson interval and n:

- Table 1, :func:`success_table`: Original / Camera / Robot / Language / Light / Background / Noise / Layout /
  Total (Original = the ``clean`` condition; every cell pools its rollouts over all suites; **Total pools every
  rollout of the LIBERO-Plus axes present**, it is not the mean of the axis rates: the paper's evaluation
  protocol in the appendix);
- Table 3, :func:`intervention_table`: black-out, gray-out and graded blur of each view, the collapse index
  with its paired-bootstrap interval, the regime;
- Table 7, :func:`placement_table`: runs grouped by the views their adversarial training attacked, every
  checkpoint;
- against a baseline run: :func:`delta_table` (percentage points), :func:`mcnemar_table` (exact McNemar
  p-values on the episodes both evaluated) and :func:`clustered_table` (Total with start states as the unit);
- over training seeds, :func:`across_seeds_table`: each seed's run against the same seed's baseline, the mean
  difference with a Student-t interval over seeds (a procedure's effect) and the pooled paired test;
- the offline probe against the closed-loop reliance ``(S(blackout_wrist) - S(blackout_third)) / S(clean)``
  over all checkpoints of all runs: :func:`probe_rollout_points`, :func:`probe_rollout_correlation`
  (Spearman, Fisher-z interval, n), and :func:`graded_probe_correlation` against the gray / blur reliance;
- plots through :mod:`lightning_vrob.plots`: the reliance map of all runs and one per run (Fig. 2 style),
  per-checkpoint curves with interval bands (:func:`run_history`), the probe-vs-rollout scatter.

Every count goes through :mod:`lightning_vrob.metrics`, so the report counts as the evaluation callback logs.
Tables use each run's latest ``global_step`` unless a step is chosen. Example::

    vrob-report runs/sft runs/direct_at runs/third_at --baseline sft --at-views third_at=third --out report/

writes ``report/table.md`` (printed too), the CSV tables and the PNG plots (:func:`write_report`).
"""

from lightning_vrob.report.build import ReportTables, build_tables, render_markdown, write_report
from lightning_vrob.report.cells import CollapseCell, collapse_cell, paired_runs, pooled_cell
from lightning_vrob.report.cli import build_parser, main, parse_across_seeds, parse_at_views
from lightning_vrob.report.curves import (
    CURVE_METRICS,
    curve_keys,
    curve_metrics,
    histories,
    metric_curve,
    reliance_inputs,
    rollout_curve,
    run_history,
)
from lightning_vrob.report.loading import ROLLOUT_FIELDS, RunData, load_run, load_runs, read_rollouts_jsonl
from lightning_vrob.report.markdown import to_markdown
from lightning_vrob.report.probe import (
    GRADED_RELIANCE,
    PROBE_METRICS,
    graded_probe_correlation,
    probe_rollout_correlation,
    probe_rollout_points,
    spearman_interval,
)
from lightning_vrob.report.tables import (
    COLUMN_CONDITIONS,
    PLACEMENT_ORDER,
    TABLE_COLUMNS,
    across_seeds_table,
    clustered_table,
    delta_table,
    intervention_columns,
    intervention_rates,
    intervention_table,
    mcnemar_table,
    placement_table,
    success_table,
)

__all__ = [
    "COLUMN_CONDITIONS",
    "CURVE_METRICS",
    "GRADED_RELIANCE",
    "PLACEMENT_ORDER",
    "PROBE_METRICS",
    "ROLLOUT_FIELDS",
    "TABLE_COLUMNS",
    "across_seeds_table",
    "CollapseCell",
    "ReportTables",
    "RunData",
    "build_parser",
    "build_tables",
    "clustered_table",
    "collapse_cell",
    "curve_keys",
    "curve_metrics",
    "delta_table",
    "graded_probe_correlation",
    "histories",
    "intervention_columns",
    "intervention_rates",
    "intervention_table",
    "load_run",
    "load_runs",
    "main",
    "mcnemar_table",
    "metric_curve",
    "paired_runs",
    "parse_across_seeds",
    "parse_at_views",
    "placement_table",
    "pooled_cell",
    "probe_rollout_correlation",
    "probe_rollout_points",
    "read_rollouts_jsonl",
    "reliance_inputs",
    "render_markdown",
    "rollout_curve",
    "run_history",
    "spearman_interval",
    "success_table",
    "to_markdown",
    "write_report",
]
