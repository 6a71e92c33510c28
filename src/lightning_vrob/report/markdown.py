"""Markdown rendering of the report tables: rates with their 95 % interval and n, footnotes that say how.

Cells round half up (31.25 -> 31.3), as tables are read by hand; NaN prints as an en dash.
"""

from __future__ import annotations

import math
from decimal import ROUND_HALF_UP, Decimal
from typing import Any

import pandas as pd

from lightning_vrob.conditions import SHIFT_AXES
from lightning_vrob.report.tables import TABLE_COLUMNS

__all__ = ["to_markdown"]

_DASH = "\u2013"


def _cell(v: Any, digits: int, signed: bool) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)) or v is pd.NA:
        return _DASH
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if not math.isfinite(v):
            return str(v)
        # round half up as tables are read by hand (31.25 -> 31.3), not Python's half-to-even on binary floats
        d = Decimal(repr(float(v))).quantize(Decimal(1).scaleb(-digits), rounding=ROUND_HALF_UP)
        d = abs(d) if d == 0 else d
        return f"{d:+.{digits}f}" if signed else f"{d:.{digits}f}"
    return str(v).replace("|", "\\|") or _DASH


def _label(row: Any) -> str:
    return " / ".join(str(x) for x in row) if isinstance(row, tuple) else str(row)


_HEADS = {
    "success": (
        "Success rates (%) at each run's evaluated checkpoint, [95 % Wilson interval] and n episodes. Original = "
        "`clean`. Every cell pools its rollouts over all suites; Total pools every rollout of the LIBERO-Plus axes "
        f"present (not the mean of the axis rates). {_DASH}: no completed rollout (excluded from Total). n counts "
        "completed episodes; a crashed episode (recorded with an error) has no outcome and is left out of the rate."
    ),
    "success_official": (
        "Success rates (%) on LIBERO-Plus's official variants (the benchmark's own task files, one episode per "
        "variant, conditions `liberoplus_<axis>`), [95 % Wilson interval] and n episodes; Original = `clean`. Total "
        "pools every official variant run. Axes with no variant run (light and background without the benchmark's "
        f"assets.zip) are {_DASH} and do not enter Total: their skipped counts are in the evaluation's plan.json."
    ),
    "interventions": (
        "View interventions: success rates (%) pooled over suites, [95 % Wilson interval] and n episodes; "
        "gray = the view replaced by its mean colour; swap = by the same camera's frame of another task's demo; "
        "collapse_index = (S(blackout_third) - S(blackout_wrist)) / "
        "S(clean), [95 % paired-bootstrap interval] over the n episodes evaluated under all three; regime from the "
        "black-outs (metrics.regime), regime_gray / regime_swap the same under gray-out / substitution."
    ),
    "placement": (
        "Attack placement: success rates (%) at every evaluated checkpoint, runs grouped by the views their "
        "adversarial training attacked (none: no AT), [95 % Wilson interval] and n episodes; collapse_index with "
        "its paired-bootstrap interval."
    ),
}


def _footnote(df: pd.DataFrame) -> str:
    kind = df.attrs.get("kind")
    if "note" in df.attrs:
        return str(df.attrs["note"])
    if kind == "delta":
        return f"Differences to {df.attrs.get('baseline')!r} in percentage points (run - baseline); {_DASH}: missing on either side."
    if kind == "pvalue":
        return (
            f"Exact McNemar test of each run against {df.attrs.get('baseline')!r} on the episodes both evaluated "
            "(same condition, suite, task, init state, seed): two-sided p-value and n paired episodes; "
            f"{_DASH}: no common episode."
        )
    if kind == "clustered":
        return (
            f"Pooled cells against {df.attrs.get('baseline')!r} with the start state (suite, task, init state) as "
            "the unit, since the axes pooled in Total share start states: diff = run - baseline (pp) with its 95 % "
            "percentile-bootstrap interval over start states, two-sided sign-flip permutation p-value over start "
            "states (exact up to 100,000 sign patterns, else Monte Carlo), clusters = start states, n = paired "
            "episodes."
        )
    if kind == "seeds":
        pairs = "; ".join(
            f"{m}: " + ", ".join(f"{r} vs {b}" for r, b in ps) for m, ps in df.attrs.get("pairs", {}).items()
        )
        return (
            "Each method against its baseline over training seeds, one (run, baseline) pair per seed on the episodes "
            "both evaluated: mean = the mean over seeds of each pair's difference (pp) with its 95 % Student-t "
            "interval over seeds and p_seeds (one-sample t-test; a training procedure's effect, with seeds as the "
            "unit); up / down = seeds above / below 0; pooled = all pairs' episodes together (pp) with its 95 % "
            "bootstrap interval and p_pooled (sign-flip test, each pair's start states as clusters: the trained "
            f"policies held fixed); n = paired episodes; per_run = each pair's difference. Pairs: {pairs}."
        )
    if kind not in _HEADS:
        return ""
    if kind not in ("success", "success_official"):
        return _HEADS[kind]
    steps, counts = df.attrs.get("step", {}), df.attrs.get("episodes", df.attrs.get("n", {}))
    per_run = []
    for run, n in counts.items():
        cells = ", ".join(f"{col} {k}" for col, k in n.items() if k)
        step = steps.get(run)
        where = f" (step {step})" if step is not None else ""
        extra = ""
        if cells:
            axes = sum(1 for col in TABLE_COLUMNS[1:-1] if n.get(col))
            extra = f" over {axes}/{len(SHIFT_AXES)} axes"
            c = df.attrs.get("crashed", {}).get(run, {})
            n_crash = sum(v for k, v in c.items() if k != "Total")
            extra += f"; {n_crash} crashed" if n_crash else ""
        per_run.append(f"{_label(run)}{where}: {cells or 'no rollouts'}{extra}")
    return _HEADS[kind] + " Rollouts per cell: " + "; ".join(per_run) + "."


def _with_interval(df: pd.DataFrame, row: Any, col: Any, text: str, digits: int) -> str:
    """``text`` followed by the cell's ``[lo, hi]`` and ``n`` from ``df.attrs`` (when recorded)."""
    if text == _DASH:
        return text
    lo, hi, n = (df.attrs.get(key, {}).get(row, {}).get(col) for key in ("lo", "hi", "n"))
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        text += f" [{_cell(lo, digits, False)}, {_cell(hi, digits, False)}]"
    if n is not None and (lo is not None or df.attrs.get("kind") == "pvalue"):
        text += f" n={int(n)}"
    return text


def _index_cell(key: Any) -> str:
    if key is None or key is pd.NA or (isinstance(key, float) and math.isnan(key)):
        return _DASH
    return str(int(key)) if isinstance(key, (int, float)) and float(key).is_integer() else str(key)


def _p_cell(p: Any) -> str:
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return _DASH
    return "<0.001" if p < 0.001 else _cell(p, 3, False)


def to_markdown(
    df: pd.DataFrame,
    *,
    digits: int = 1,
    signed: bool | None = None,
    footnote: str | None = None,
    intervals: bool = True,
) -> str:
    """A GitHub-Markdown table of ``df`` (index as first column(s)) and a footnote.

    Args:
        df: the table; NaN cells print as an en dash. A MultiIndex prints one column per level.
        digits: decimals of float cells (``df.attrs["digits"]`` may override it per column).
        signed: print ``+``/``-`` signs (default: True for :func:`delta_table` output; ``df.attrs["signed"]``
            may name columns to sign regardless).
        footnote: text under the table (default: built from ``df.attrs``, with the rollouts per cell).
        intervals: print each cell's ``[lo, hi]`` and ``n=`` from ``df.attrs`` beside its value (the report's
            tables record them); p-value tables print ``n=`` paired episodes.

    Example:
        >>> import pandas as pd
        >>> print(to_markdown(pd.DataFrame({"Total": [62.7, float("nan")]}, index=["SFT", "AT"]), footnote=""))
        | run | Total |
        |:----|------:|
        | SFT |  62.7 |
        | AT  |     – |
    """
    if signed is None:
        signed = df.attrs.get("kind") == "delta"
    pvalue = df.attrs.get("kind") == "pvalue"
    signed_cols = set(df.attrs.get("signed", ()))
    levels = list(df.index.names) if isinstance(df.index, pd.MultiIndex) else [df.index.name]
    header = [str(n or "run") for n in levels] + [str(c) for c in df.columns]
    col_digits = [int(df.attrs.get("digits", {}).get(c, digits)) for c in df.columns]
    body = []
    for i, row in zip(df.index, df.itertuples(index=False), strict=True):
        keys = list(i) if isinstance(i, tuple) else [i]
        cells = []
        for col, v, d in zip(df.columns, row, col_digits, strict=True):
            is_p = pvalue or col == "p_value" or str(col).startswith("p_")
            text = _p_cell(v) if is_p else _cell(v, d, signed or col in signed_cols)
            cells.append(_with_interval(df, i, col, text, d) if intervals else text)
        body.append([*(_index_cell(k) for k in keys), *cells])
    numeric = [False] * len(levels) + [pd.api.types.is_numeric_dtype(df[c]) for c in df.columns]
    widths = [max(3, len(h), *(len(r[j]) for r in body)) for j, h in enumerate(header)]

    def fmt(cells: list[str]) -> str:
        return (
            "| "
            + " | ".join(c.rjust(w) if num else c.ljust(w) for c, w, num in zip(cells, widths, numeric, strict=True))
            + " |"
        )

    rule = (
        "|"
        + "|".join(
            ("-" * (w + 1) + ":") if num else (":" + "-" * (w + 1)) for w, num in zip(widths, numeric, strict=True)
        )
        + "|"
    )
    lines = [fmt(header), rule, *(fmt(r) for r in body)]
    note = _footnote(df) if footnote is None else footnote
    return "\n".join(lines) + (f"\n\n{note}" if note else "")
