"""The paper's tables from loaded runs, as DataFrames (success rates in %, intervals in ``attrs``).

- :func:`success_table`: Table 1 (Original / seven LIBERO-Plus axes / Total);
- :func:`intervention_table`: Table 3 (clean, black-out, gray-out and graded blur of each view, the collapse
  index with its paired-bootstrap interval, the regime);
- :func:`placement_table`: Table 7 (runs grouped by the views their adversarial training attacked, every
  evaluated checkpoint: clean, wrist black-out, third black-out);
- :func:`delta_table`: differences against a baseline run (percentage points);
- :func:`mcnemar_table`: exact McNemar p-values of every run against a baseline on their common episodes;
- :func:`clustered_table`: the pooled columns (Total) against a baseline with start states as clusters;
- :func:`across_seeds_table`: a method against its baseline over training seeds (each seed's run against the
  same seed's baseline).

Rates count completed episodes (:class:`lightning_vrob.metrics.SuccessStat`, as the evaluation callback
logs them): an episode recorded with an ``error`` (policy error, worker death) has no outcome, is left out of
the rate and counted in ``crashed``. Every table's ``attrs`` holds, per row and column, ``"n"`` (completed
episodes: the rate's denominator), ``"lo"``/``"hi"`` (the 95 % Wilson interval in %, or the collapse index's
interval), ``"episodes"`` (recorded, crashed ones included), ``"crashed"``, and per row ``"step"`` (the
checkpoint used); :func:`lightning_vrob.report.to_markdown` prints them beside every rate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from lightning_vrob.conditions import OFFICIAL_CONDITIONS, SHIFT_AXES, VIEW_NAMES, parse_condition
from lightning_vrob.metrics import (
    DEFAULT_SUFFICIENT_RATIO,
    SuccessStat,
    across_seeds_test,
    clustered_paired_test,
    regime,
)
from lightning_vrob.report.cells import (
    CollapseCell,
    clustered_cell,
    clustered_pairs,
    collapse_cell,
    condition_rates,
    mcnemar_cell,
    pooled_cell,
)
from lightning_vrob.report.loading import RunData

__all__ = [
    "COLUMN_CONDITIONS",
    "PLACEMENT_ORDER",
    "TABLE_COLUMNS",
    "across_seeds_table",
    "clustered_table",
    "delta_table",
    "intervention_columns",
    "intervention_rates",
    "intervention_table",
    "mcnemar_table",
    "placement_table",
    "success_table",
    "OFFICIAL_COLUMN_CONDITIONS",
]

TABLE_COLUMNS: tuple[str, ...] = (
    "Original",
    "Camera",
    "Robot",
    "Language",
    "Light",
    "Background",
    "Noise",
    "Layout",
    "Total",
)
"""Columns of the paper's success tables."""

COLUMN_CONDITIONS: dict[str, tuple[str, ...]] = {
    "Original": ("clean",),
    **{axis.capitalize(): (axis,) for axis in SHIFT_AXES},
    "Total": SHIFT_AXES,
}
"""Conditions each table column pools."""

OFFICIAL_COLUMN_CONDITIONS: dict[str, tuple[str, ...]] = {
    "Original": ("clean",),
    **{axis.capitalize(): (f"liberoplus_{axis}",) for axis in SHIFT_AXES},
    "Total": OFFICIAL_CONDITIONS,
}
"""Conditions each column of the official-variant table pools (LIBERO-Plus's own tasks, ``liberoplus_<axis>``)."""

PLACEMENT_ORDER: tuple[str, ...] = ("third", "wrist", "both", "none")
"""Row order of :func:`placement_table` by attacked views (then any other tag, then ``unknown``)."""

_RATE_ATTRS = ("n", "lo", "hi", "episodes", "crashed")


def _new_attrs(kind: str, **extra: Any) -> dict[str, Any]:
    return {"kind": kind, "step": {}, **{k: {} for k in _RATE_ATTRS}, **extra}


def _put(attrs: dict[str, Any], row: Any, col: str, cell: SuccessStat | CollapseCell) -> float:
    """Record a cell's counts and interval in ``attrs`` and return the value to tabulate (rates in %)."""
    if isinstance(cell, CollapseCell):
        for key, v in (("n", cell.n), ("lo", cell.lo), ("hi", cell.hi)):
            attrs[key].setdefault(row, {})[col] = v
        return cell.value
    lo, hi = cell.interval
    for key, v in (("n", cell.completed), ("lo", 100 * lo), ("hi", 100 * hi)):
        attrs[key].setdefault(row, {})[col] = v
    attrs["episodes"].setdefault(row, {})[col] = cell.episodes
    attrs["crashed"].setdefault(row, {})[col] = cell.crashed
    return 100.0 * cell.rate


def success_table(runs: Sequence[RunData], step: int | None = None, *, official: bool = False) -> pd.DataFrame:
    """The paper's success table: one row per run, columns :data:`TABLE_COLUMNS`, success rates in %.

    With ``official=True`` the axis columns and Total are LIBERO-Plus's official variants (conditions
    ``liberoplus_<axis>``, :data:`OFFICIAL_COLUMN_CONDITIONS`) instead of the library's runtime shifts: the two
    are different measurements and never share a table (``attrs["kind"]`` is ``"success_official"``).

    Original is the ``clean`` condition, each axis pools its rollouts over all suites, and Total pools every
    rollout of the LIBERO-Plus axes present (axes without rollouts are NaN and do not enter Total). Rates are
    over completed episodes (see the module docstring).

    Args:
        runs: loaded runs (row order).
        step: the checkpoint (``global_step``) to tabulate for every run; None: each run's latest.

    Returns:
        A DataFrame indexed by run name. ``df.attrs`` holds ``"step"`` (run -> step used or None), ``"n"``
        (run -> column -> completed episodes pooled), ``"lo"``/``"hi"`` (run -> column -> 95 % Wilson interval
        in %), ``"episodes"`` and ``"crashed"`` (run -> column -> recorded / crashed episodes) and
        ``"kind": "success"``.

    Raises:
        ValueError: ``step`` is missing in a run (see :meth:`RunData.select`).

    Example:
        >>> import pandas as pd
        >>> from pathlib import Path
        >>> df = pd.DataFrame({"suite": "s", "task_id": 0, "init_state": [0, 0, 0, 1], "seed": 0, "severity": None,
        ...                    "condition": ["clean", "camera", "noise", "noise"],
        ...                    "success": [True, True, False, True], "crashed": [False] * 4,
        ...                    "global_step": pd.array([None] * 4, dtype="Int64")})
        >>> t = success_table([RunData("a", Path("."), df, pd.DataFrame())])
        >>> t.loc["a", ["Original", "Camera", "Noise"]].tolist(), round(float(t.loc["a", "Total"]), 2)  # Total: 2 of 3
        ([100.0, 100.0, 50.0], 66.67)
    """
    rows: dict[str, dict[str, float]] = {}
    attrs = _new_attrs("success_official" if official else "success")
    columns = OFFICIAL_COLUMN_CONDITIONS if official else COLUMN_CONDITIONS
    for run in runs:
        df, used = run.select(step)
        attrs["step"][run.name] = used
        rows[run.name] = {col: _put(attrs, run.name, col, pooled_cell(df, columns[col])) for col in TABLE_COLUMNS}
    out = pd.DataFrame.from_dict(rows, orient="index", columns=list(TABLE_COLUMNS)).astype(float)
    out.index.name = "run"
    out.attrs = attrs
    return out


def intervention_rates(run: RunData, step: int | None = None) -> dict[str, float]:
    """``condition -> success rate`` (fraction, pooled over suites) of one evaluation of ``run``."""
    return condition_rates(run.select(step)[0])


def intervention_columns(conditions: Sequence[str]) -> list[str]:
    """Table-3 columns for the conditions seen: clean, both black-outs, both gray-outs and both substitutions (when
    any), then ``blur_third_<s>``/``blur_wrist_<s>`` per strength seen (ascending).

    Example:
        >>> intervention_columns(["blur_wrist_8", "gray_third", "clean", "blur_third_6"])
        ['clean', 'blackout_third', 'blackout_wrist', 'gray_third', 'gray_wrist', 'blur_third_6', 'blur_wrist_6', 'blur_third_8', 'blur_wrist_8']
    """
    strengths: dict[float, str] = {}
    kinds: set[str] = set()
    for c in conditions:
        try:
            cond = parse_condition(c)
        except ValueError:
            continue
        kinds.add(cond.kind)
        if cond.kind == "blur" and cond.strength is not None:
            strengths[cond.strength] = c.rsplit("_", 1)[1]
    cols = ["clean", *(f"blackout_{v}" for v in VIEW_NAMES)]
    for kind in ("gray", "swap"):
        cols += [f"{kind}_{v}" for v in VIEW_NAMES] if kind in kinds else []
    for s in sorted(strengths):
        cols += [f"blur_{v}_{strengths[s]}" for v in VIEW_NAMES]
    return cols


def _regime_of(rates: Mapping[str, float], sufficient_ratio: float, kind: str = "blackout") -> str:
    c, t, w = (rates.get(k, math.nan) for k in ("clean", f"{kind}_third", f"{kind}_wrist"))
    if not all(math.isfinite(v) for v in (c, t, w)):
        return ""
    return regime(c / 100, t / 100, w / 100, sufficient_ratio=sufficient_ratio)


def _view_row(
    attrs: dict[str, Any],
    row: Any,
    df: pd.DataFrame,
    cols: Sequence[str],
    sufficient_ratio: float,
    resamples: int,
    seed: int,
) -> dict[str, Any]:
    out: dict[str, Any] = {c: _put(attrs, row, c, pooled_cell(df, [c])) for c in cols}
    out["collapse_index"] = _put(attrs, row, "collapse_index", collapse_cell(df, resamples=resamples, seed=seed))
    out["regime"] = _regime_of(out, sufficient_ratio)
    for kind in ("gray", "swap"):  # the regime read under the other removals, when the run has them
        if f"{kind}_third" in cols:
            out[f"regime_{kind}"] = _regime_of(out, sufficient_ratio, kind)
    return out


def intervention_table(
    runs: Sequence[RunData],
    step: int | None = None,
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
    *,
    resamples: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """The black-out table (paper Table 3): view-intervention success rates (%), collapse index, regime per run.

    Columns: :func:`intervention_columns` of the conditions seen in any run, ``collapse_index`` (of the pooled
    rates; its interval in ``attrs`` is the paired bootstrap over the episodes evaluated under clean and both
    black-outs, :func:`lightning_vrob.metrics.collapse_index_interval`) and ``regime``
    (:func:`lightning_vrob.metrics.regime`; empty where clean or a black-out is missing), and ``regime_gray`` /
    ``regime_swap``, the regime read under gray-out / substitution, when a run has them. Empty DataFrame when no
    run has a view-intervention rollout.

    Args:
        runs: loaded runs.
        step: checkpoint for every run (None: each run's latest).
        sufficient_ratio: of the regime.
        resamples: bootstrap resamples of the collapse-index interval.
        seed: bootstrap seed.

    Raises:
        ValueError: ``step`` is missing in a run.
    """
    per_run = {run.name: run.select(step) for run in runs}
    seen = sorted({str(c) for df, _ in per_run.values() for c in df["condition"].unique()})
    cols = intervention_columns(seen)
    if not any(c in seen for c in cols[1:]):
        return pd.DataFrame()
    attrs = _new_attrs("interventions", digits={"collapse_index": 2})
    rows = {}
    for name, (df, used) in per_run.items():
        attrs["step"][name] = used
        rows[name] = _view_row(attrs, name, df, cols, sufficient_ratio, resamples, seed)
    extra = [f"regime_{k}" for k in ("gray", "swap") if f"{k}_third" in cols]
    out = pd.DataFrame.from_dict(rows, orient="index", columns=[*cols, "collapse_index", "regime", *extra])
    out.index.name = "run"
    out.attrs = attrs
    return out


def _placement_rank(tag: str) -> tuple[int, str]:
    if tag in PLACEMENT_ORDER:
        return PLACEMENT_ORDER.index(tag), tag
    return (len(PLACEMENT_ORDER) + 1 if tag == "unknown" else len(PLACEMENT_ORDER)), tag


def placement_table(
    runs: Sequence[RunData],
    at_views: Mapping[str, str] | None = None,
    *,
    conditions: Sequence[str] = ("clean", "blackout_wrist", "blackout_third"),
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
    resamples: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """The attack-placement table (paper Table 7): success (%) at every evaluated checkpoint, runs grouped by
    the views their adversarial training attacked.

    Args:
        runs: loaded runs.
        at_views: ``run name -> tag`` (``third``, ``wrist``, ``both``, ``none`` or any label); a run not named
            here is tagged with :attr:`RunData.at_views` (its ``config.json``), else ``unknown``.
        conditions: success columns (the paper's: clean, wrist black-out, third black-out).
        sufficient_ratio: of the regime.
        resamples: bootstrap resamples of the collapse-index interval.
        seed: bootstrap seed.

    Returns:
        Indexed by ``(AT views, run, step)`` (:data:`PLACEMENT_ORDER`, then run order, then step), columns
        ``conditions``, ``collapse_index`` and ``regime`` (both empty where clean or a black-out is missing);
        ``attrs`` as in :func:`success_table`, keyed by the index tuples. Empty when no run has rollouts.

    Raises:
        ValueError: ``at_views`` names a run that is not in ``runs``.
    """
    names = [r.name for r in runs]
    unknown = sorted(set(at_views or {}) - set(names))
    if unknown:
        raise ValueError(f"at_views: no run named {unknown}; the runs are {names}")
    attrs = _new_attrs("placement", digits={"collapse_index": 2})
    rows: dict[tuple[str, str, Any], dict[str, Any]] = {}
    for run in runs:
        tag = (at_views or {}).get(run.name) or run.at_views or "unknown"
        for step in run.steps or [None]:
            df, used = run.select(step)
            if df.empty:
                continue
            key = (tag, run.name, used)
            attrs["step"][key] = used
            rows[key] = _view_row(attrs, key, df, conditions, sufficient_ratio, resamples, seed)
    if not rows:
        return pd.DataFrame()
    order = sorted(rows, key=lambda k: (_placement_rank(k[0]), names.index(k[1]), -1 if k[2] is None else k[2]))
    out = pd.DataFrame([rows[k] for k in order], columns=[*conditions, "collapse_index", "regime"])
    out.index = pd.MultiIndex.from_tuples(order, names=["AT views", "run", "step"])
    out.attrs = attrs
    return out


def delta_table(table: pd.DataFrame, baseline: str) -> pd.DataFrame:
    """Differences of every other run against ``baseline`` (percentage points for rate columns).

    Args:
        table: a table from :func:`success_table` or :func:`intervention_table` (non-numeric columns dropped).
        baseline: the name of the baseline run (a row of ``table``).

    Returns:
        One row per non-baseline run; NaN where either side lacks the cell. ``attrs["baseline"]`` is set.

    Raises:
        ValueError: ``baseline`` is not a run of ``table`` (the message lists the runs).
    """
    if baseline not in table.index:
        raise ValueError(f"baseline: no run named {baseline!r}; the runs are {list(table.index)}")
    num = table.select_dtypes("number")
    out = num.drop(index=baseline) - num.loc[baseline]
    out.attrs = {"kind": "delta", "baseline": baseline, "digits": dict(table.attrs.get("digits", {}))}
    return out


def _baseline_rows(runs: Sequence[RunData], baseline: str, step: int | None) -> pd.DataFrame:
    """The baseline run's episode rows at ``step``, for the tables that pair every run with it.

    Raises:
        ValueError: ``baseline`` is not a run name, or ``step`` is missing in it.
    """
    names = [r.name for r in runs]
    if baseline not in names:
        raise ValueError(f"baseline: no run named {baseline!r}; the runs are {names}")
    return runs[names.index(baseline)].select(step)[0]


def mcnemar_table(
    runs: Sequence[RunData],
    baseline: str,
    step: int | None = None,
    columns: Mapping[str, Sequence[str]] | Sequence[str] | None = None,
) -> pd.DataFrame:
    """Exact McNemar p-values of every run against ``baseline`` on the same episodes, per table column.

    Each run and the baseline are paired episode by episode (same condition, suite, task, init state, seed and
    severity; :func:`lightning_vrob.report.cells.paired_runs`) and compared with
    :func:`lightning_vrob.metrics.mcnemar_exact`; episodes only one side evaluated are left out.

    Args:
        runs: loaded runs, the baseline among them.
        baseline: name of the baseline run (e.g. SFT).
        step: checkpoint for every run (None: each run's latest).
        columns: ``column -> conditions`` pooled per column, or condition names (one column each); None: the
            success-table columns (:data:`COLUMN_CONDITIONS`).

    Returns:
        One row per non-baseline run, the p-values (nan without common episodes); ``attrs["n"]`` holds the
        paired episodes per cell, ``attrs["b01"]``/``attrs["b10"]`` the discordant counts (run failed where the
        baseline succeeded / the reverse), ``attrs["kind"] = "pvalue"``.

    Raises:
        ValueError: ``baseline`` is not a run name, or ``step`` is missing in a run.
    """
    base_df = _baseline_rows(runs, baseline, step)
    if columns is None:
        cols: dict[str, tuple[str, ...]] = dict(COLUMN_CONDITIONS)
    elif isinstance(columns, Mapping):
        cols = {str(k): tuple(v) for k, v in columns.items()}
    else:
        cols = {str(c): (str(c),) for c in columns}
    attrs: dict[str, Any] = {"kind": "pvalue", "baseline": baseline, "step": {}, "n": {}, "b01": {}, "b10": {}}
    rows = {}
    for run in runs:
        if run.name == baseline:
            continue
        df, used = run.select(step)
        attrs["step"][run.name] = used
        row = {}
        for col, conds in cols.items():
            res = mcnemar_cell(df, base_df, conds)
            row[col] = res["p_value"]
            for k in ("n", "b01", "b10"):
                attrs[k].setdefault(run.name, {})[col] = res[k]
        rows[run.name] = row
    out = pd.DataFrame.from_dict(rows, orient="index", columns=list(cols)).astype(float)
    out.index.name = "run"
    out.attrs = attrs
    return out


def clustered_table(
    runs: Sequence[RunData],
    baseline: str,
    step: int | None = None,
    columns: Mapping[str, Sequence[str]] | None = None,
    *,
    resamples: int = 100_000,
) -> pd.DataFrame:
    """Pooled cells of every run against ``baseline`` with the start state as the unit of the test.

    Total pools the seven LIBERO-Plus axes over the same start states, so its episodes are not independent and
    :func:`mcnemar_table`'s Total p-value is optimistic; here each cell goes through
    :func:`lightning_vrob.report.cells.clustered_cell` (sign-flip permutation test over start states and a
    bootstrap interval of the difference).

    Args:
        runs: loaded runs, the baseline among them.
        baseline: name of the baseline run.
        step: checkpoint for every run (None: each run's latest).
        columns: ``cell -> conditions`` (default: the success-table columns that pool several conditions, i.e.
            Total).
        resamples: permutation draws (when not exact) and bootstrap resamples.

    Returns:
        One row per (non-baseline run, cell): ``diff`` (run - baseline, pp), ``p_value``, ``clusters`` (start
        states) and ``n`` (paired episodes); ``attrs["lo"]``/``attrs["hi"]`` hold the interval of ``diff``,
        ``attrs["kind"] = "clustered"``.

    Raises:
        ValueError: ``baseline`` is not a run name, or ``step`` is missing in a run.
    """
    base_df = _baseline_rows(runs, baseline, step)
    if columns is None:
        cols = {c: conds for c, conds in COLUMN_CONDITIONS.items() if len(conds) > 1}
    else:
        cols = {str(k): tuple(v) for k, v in columns.items()}
    rows: dict[tuple[str, str], dict[str, float]] = {}
    attrs: dict[str, Any] = {"kind": "clustered", "baseline": baseline, "step": {}, "lo": {}, "hi": {}}
    attrs["digits"] = {"diff": 1, "clusters": 0, "n": 0}
    for run in runs:
        if run.name == baseline:
            continue
        df, used = run.select(step)
        for col, conds in cols.items():
            res = clustered_cell(df, base_df, conds, resamples=resamples)
            key = (run.name, col)
            attrs["step"][key] = used
            rows[key] = {
                "diff": 100 * res["diff"],
                "p_value": res["p_value"],
                "clusters": res["clusters"],
                "n": res["n"],
            }
            attrs["lo"][key] = {"diff": 100 * res["lo"]}
            attrs["hi"][key] = {"diff": 100 * res["hi"]}
    out = pd.DataFrame.from_dict(rows, orient="index", columns=["diff", "p_value", "clusters", "n"]).astype(float)
    out.index = pd.MultiIndex.from_tuples(list(rows), names=["run", "cell"]) if rows else out.index
    out.attrs = attrs
    return out


def _check_seed_groups(runs: Sequence[RunData], groups: Mapping[str, Sequence[tuple[str, str]]]) -> None:
    names = [r.name for r in runs]
    if not groups:
        raise ValueError("groups: expected at least one method with (run, baseline) pairs, got none")
    for method, pairs in groups.items():
        if not pairs:
            raise ValueError(f"groups[{method!r}]: expected at least one (run, baseline) pair, got none")
        for pair in pairs:
            if not isinstance(pair, (tuple, list)) or len(pair) != 2:
                raise ValueError(f"groups[{method!r}]: expected (run, baseline) pairs, got {pair!r}")
            run, base = pair
            for name in (run, base):
                if name not in names:
                    raise ValueError(f"groups[{method!r}]: no run named {name!r}; the runs are {names}")
            if run == base:
                raise ValueError(f"groups[{method!r}]: run {run!r} is paired with itself")
        seen = [run for run, _ in pairs]
        if len(set(seen)) != len(seen):
            raise ValueError(f"groups[{method!r}]: a run appears twice in {seen}")


def across_seeds_table(
    runs: Sequence[RunData],
    groups: Mapping[str, Sequence[tuple[str, str]]],
    step: int | None = None,
    columns: Mapping[str, Sequence[str]] | None = None,
    *,
    resamples: int = 100_000,
) -> pd.DataFrame:
    """Each method against its baseline over training seeds: does the *procedure* help, not one trained policy.

    :func:`mcnemar_table` and :func:`clustered_table` compare two trained policies; two seeds of one procedure
    can differ by more than two procedures do. Here every method comes with one ``(run, baseline)`` pair per
    seed (e.g. ``("sft_swap_s1", "sft_s1")``: the same seed's SFT, evaluated on the same episodes). Per cell:

    - over seeds (:func:`lightning_vrob.metrics.across_seeds_test`): each pair's paired difference on its
      common episodes is one observation; ``mean`` with its Student-t interval, ``p_seeds`` (one-sample t-test),
      ``up``/``down`` (seeds above / below 0);
    - pooled (:func:`lightning_vrob.metrics.clustered_paired_test`): every pair's episodes together, each
      (pair, start state) a cluster; ``pooled`` with its bootstrap interval and ``p_pooled``. It holds the
      trained policies fixed (the episodes are the only noise), so it answers "are these runs better than their
      baselines on these episodes", a narrower question than ``p_seeds``.

    Args:
        runs: loaded runs, every named run and baseline among them.
        groups: ``method -> [(run, baseline), ...]``, one pair per seed.
        step: checkpoint for every run (None: each run's latest).
        columns: ``cell -> conditions`` (default: every success-table column, Total included).
        resamples: permutation draws (when not exact) and bootstrap resamples of the pooled test.

    Returns:
        One row per (method, cell): ``seeds`` (pairs with common episodes), ``up``, ``down``, ``mean`` and
        ``pooled`` (pp), ``p_seeds``, ``p_pooled``, ``n`` (paired episodes, all pairs), ``per_run`` (each pair's
        difference in pp); ``attrs["lo"]``/``attrs["hi"]`` hold the intervals of ``mean`` (clipped to
        [-100, 100]) and ``pooled``, ``attrs["kind"] = "seeds"``. Cells without common episodes in any pair are left out.

    Raises:
        ValueError: ``groups`` is empty, names a run that is not loaded, pairs a run with itself or lists a
            run twice for one method; ``step`` is missing in a run.
    """
    _check_seed_groups(runs, groups)
    by_name = {r.name: r for r in runs}
    cols = dict(COLUMN_CONDITIONS) if columns is None else {str(k): tuple(v) for k, v in columns.items()}
    frames: dict[str, pd.DataFrame] = {}
    used: dict[str, int | None] = {}
    for method_pairs in groups.values():
        for name in (n for pair in method_pairs for n in pair):
            if name not in frames:
                frames[name], used[name] = by_name[name].select(step)
    order = ["seeds", "up", "down", "mean", "p_seeds", "pooled", "p_pooled", "n", "per_run"]
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    attrs: dict[str, Any] = {"kind": "seeds", "step": {}, "lo": {}, "hi": {}, "pairs": {}, "signed": ["mean", "pooled"]}
    attrs["digits"] = {"seeds": 0, "up": 0, "down": 0, "mean": 1, "pooled": 1, "n": 0}
    for method, pairs in groups.items():
        attrs["pairs"][method] = [tuple(p) for p in pairs]
        for col, conds in cols.items():
            diffs, a_all, b_all, clusters, per_run = [], [], [], [], []
            for i, (run, base) in enumerate(pairs):
                a, b, cl = clustered_pairs(frames[run], frames[base], conds)
                if not cl:
                    continue
                d = (sum(a) - sum(b)) / len(a)
                diffs.append(d)
                per_run.append(f"{run} {100 * d:+.1f}")
                a_all += a
                b_all += b
                clusters += [(i, *c) for c in cl]  # a start state of one pair is not the same cluster in another
            if not diffs:
                continue
            seeds = across_seeds_test(diffs)
            pooled = clustered_paired_test(a_all, b_all, clusters, resamples=resamples)
            key = (method, col)
            steps = {used[n] for pair in pairs for n in pair}
            attrs["step"][key] = steps.pop() if len(steps) == 1 else None
            rows[key] = {
                "seeds": seeds["seeds"],
                "up": seeds["up"],
                "down": seeds["down"],
                "mean": 100 * seeds["mean"],
                "p_seeds": seeds["p_value"],
                "pooled": 100 * pooled["diff"],
                "p_pooled": pooled["p_value"],
                "n": pooled["n"],
                "per_run": ", ".join(per_run),
            }
            # a difference of two rates lies in [-100, 100] pp; the t-interval of 2-3 seeds can reach past it
            lo, hi = 100 * seeds["lo"], 100 * seeds["hi"]  # nan with one seed: max/min would turn it into +-100
            attrs["lo"][key] = {"mean": lo if math.isnan(lo) else max(-100.0, lo), "pooled": 100 * pooled["lo"]}
            attrs["hi"][key] = {"mean": hi if math.isnan(hi) else min(100.0, hi), "pooled": 100 * pooled["hi"]}
    out = pd.DataFrame.from_dict(rows, orient="index", columns=order)
    out = out.astype({c: float for c in order if c != "per_run"}) if rows else out
    out.index = pd.MultiIndex.from_tuples(list(rows), names=["method", "cell"]) if rows else out.index
    out.attrs = attrs
    return out
