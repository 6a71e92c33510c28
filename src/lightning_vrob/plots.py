"""PNG plots of view-reliance diagnostics: the one place pictures are drawn (the callback and the report call it).

Units: every input rate is a success *fraction* in ``[0, 1]`` (what :mod:`lightning_vrob.metrics` computes and
the loggers log) and every interval a ``(lo, hi)`` pair of fractions (e.g. the 95 % Wilson interval of
:func:`lightning_vrob.metrics.wilson_interval`); success axes are drawn in percent. Figures use the Agg canvas
directly, so pyplot's global backend is left alone.

- :func:`plot_reliance_map`: the paper's two-dimensional view-reliance map (Fig. 4): success under
  third-person-view corruption on the horizontal axis, under wrist-view corruption on the vertical axis; one
  marker per intervention kind (black-out, gray-out) and a line through the graded-blur strengths. The
  quadrants are the regimes of :func:`lightning_vrob.metrics.regime` (lower right: wrist-dominant; upper left:
  third-dominant; upper right: either sufficient; lower left: both needed). One policy (``rates`` maps
  conditions to rates) also gets the Fig.-2-style panel of success per intervention and view; several
  policies (``rates`` maps names to such mappings) share one map, a colour each.
- :func:`plot_curves`: success per condition and other logged diagnostics against the training step, one
  point per evaluated checkpoint (paper Fig. 2c), with interval bands; one policy or several.
- :func:`plot_probe_scatter`: an offline probe metric against the closed-loop reliance, one point per
  checkpoint, with the rank correlation in the panel title.
- :func:`plot_success_profile`: the paper's Table 1 as a picture: success per column (Original, the seven
  LIBERO-Plus axes, Total) with interval bars, one colour per policy side by side.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from lightning_vrob._checks import is_int
from lightning_vrob.conditions import VIEW_NAMES, format_strength, parse_condition
from lightning_vrob.metrics import DEFAULT_SUFFICIENT_RATIO, REGIMES, EvalPoint
from lightning_vrob.metrics import regime as regime_of

__all__ = ["corruption_pairs", "plot_curves", "plot_probe_scatter", "plot_reliance_map", "plot_success_profile"]

Interval = tuple[float, float]

_KIND_MARKERS = {"blackout": "s", "gray": "D", "swap": "^", "blur": "o"}
_QUADRANTS = (
    (0.02, 0.02, "both needed", "left", "bottom"),
    (0.98, 0.02, "wrist dominant", "right", "bottom"),
    (0.02, 0.98, "third dominant", "left", "top"),
    (0.98, 0.98, "either sufficient", "right", "top"),
)


# ---------------------------------------------------------------------------------------------- helpers
def _figure(width: float, height: float, nrows: int = 1, ncols: int = 1, **grid: Any) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)  # Agg canvas without touching pyplot's global backend
    return fig, fig.subplots(nrows, ncols, squeeze=False, **grid)


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _color(i: int) -> Any:
    from matplotlib import colormaps

    return colormaps["tab10"](i % 10)


# A study has more runs than tab10 has colours (14 in v2): past the first ten, colour repeats, so the series are
# told apart by marker and line style too. Every plot that draws one series per run takes its style from here.
_SERIES_MARKERS = ("o", "s", "D", "^")
_SERIES_LINES = ("-", "--", ":", "-.")
_SERIES_HATCHES = (None, "//", "..", "xx")  # bars have no marker or line style


def _cycle(i: int) -> int:
    """How many times the i-th run's colour has come round before (0 for the first ten runs)."""
    return (i // 10) % len(_SERIES_MARKERS)


def _series(i: int) -> dict[str, Any]:
    """Colour, marker and line style of the i-th run's series (unique for i < 40)."""
    return {"color": _color(i), "marker": _SERIES_MARKERS[_cycle(i)], "ls": _SERIES_LINES[_cycle(i)]}


def _finite(x: Any) -> bool:
    try:
        return x is not None and math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _interval(iv: Any) -> Interval | None:
    """A finite ``(lo, hi)`` pair, else None (missing or nan intervals draw no bar)."""
    if iv is None or isinstance(iv, (str, bytes)) or len(iv) != 2 or not all(_finite(v) for v in iv):
        return None
    return float(iv[0]), float(iv[1])


def _kind(key: str) -> str:
    """The condition kind of ``key`` (``clean``, ``shift``, ``blackout``, ``gray``, ``blur``), or ``""``."""
    try:
        return parse_condition(key).kind
    except ValueError:
        return ""


def _is_success(key: str) -> bool:
    """Whether ``key`` names a success rate: a condition, Total or ``val/rollout/[<name>/]<condition>[/<suite>]/success``
    (an evaluator's name first)."""
    parts = [key]
    if key.startswith("val/rollout/") and key.endswith("/success"):
        parts = key[len("val/rollout/") :].split("/")[:2]  # the condition, or an evaluator's name and the condition
    return any(k == "shift_total" or _kind(k) != "" for k in parts)


def corruption_pairs(conditions: Iterable[str]) -> list[tuple[str, str, str]]:
    """The reliance-map pairs among ``conditions``: ``(label, third-side condition, wrist-side condition)``.

    Black-out first, then gray-out, then blur in ascending strength; a pair is listed when both sides are
    present.

    Example:
        >>> corruption_pairs(["clean", "blur_wrist_6", "blackout_third", "blur_third_6", "blackout_wrist"])
        [('blackout', 'blackout_third', 'blackout_wrist'), ('blur 6', 'blur_third_6', 'blur_wrist_6')]
    """
    third, wrist = VIEW_NAMES
    found: dict[tuple[int, float, str], str] = {}
    order = tuple(_KIND_MARKERS)
    for c in conditions:
        try:
            cond = parse_condition(c)
        except ValueError:
            continue
        if cond.is_view_intervention:
            found[(order.index(cond.kind), cond.strength or 0.0, str(cond.view))] = c
    pairs = []
    for kind_i, strength in sorted({(k, s) for k, s, _ in found}):
        t, w = found.get((kind_i, strength, third)), found.get((kind_i, strength, wrist))
        if t and w:
            kind = order[kind_i]
            pairs.append((f"blur {format_strength(strength)}" if kind == "blur" else kind, t, w))
    return pairs


def _per_policy(value: Any, name: str, single: bool) -> dict[str, Any]:
    """Normalise a per-policy argument: one policy's value, or a mapping policy name -> value."""
    if value is None:
        return {}
    if single:
        return {"": value}
    if not isinstance(value, Mapping):
        raise ValueError(f"{name}: with several policies expected a mapping policy name -> value, got {value!r}")
    return dict(value)


# ---------------------------------------------------------------------------------------------- reliance map
def plot_reliance_map(
    rates: Mapping[str, float] | Mapping[str, Mapping[str, float]],
    path: str | Path,
    *,
    title: str | None = None,
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
    regime: str | Mapping[str, str] | None = None,
    intervals: Mapping[str, Interval] | Mapping[str, Mapping[str, Interval]] | None = None,
    threshold: float | None = None,
) -> Path:
    """Write the view-reliance map of one policy (with the Fig.-2 panel) or of several policies as a PNG.

    Args:
        rates: one policy's ``condition -> success rate`` (pooled), or ``policy name -> {condition: rate}``
            for several. Uses ``clean`` and every ``blackout``/``gray``/``blur_<s>`` pair of the two views
            present (:func:`corruption_pairs`); nan rates are not drawn.
        path: output file (parents are created).
        title: figure title.
        sufficient_ratio: the regime's sufficiency ratio (:func:`lightning_vrob.metrics.regime`); with one
            policy the quadrant lines are drawn at ``sufficient_ratio * S(clean)``, its regime boundaries.
        regime: the regime to print (one policy: a name; several: ``policy -> name``); None computes it from
            the black-outs where clean and both black-outs are known.
        intervals: ``condition -> (lo, hi)`` (or ``policy -> {condition: (lo, hi)}``), drawn as error bars.
        threshold: draw the quadrant lines at this success fraction instead (default with several policies:
            ``sufficient_ratio``, each policy's regime being relative to its own clean success).

    Returns:
        The path written.

    Raises:
        ValueError: no policy has a corruption pair to plot, a regime is not a regime name, ``threshold`` is
            outside ``(0, 1)`` or ``sufficient_ratio`` outside ``(0, 1]``.

    Example:
        >>> import tempfile, os
        >>> p = plot_reliance_map({"clean": 0.9, "blackout_third": 0.85, "blackout_wrist": 0.0},
        ...                       os.path.join(tempfile.mkdtemp(), "map.png"), intervals={"clean": (0.8, 0.95)})
        >>> p.stat().st_size > 0
        True
    """
    if not isinstance(rates, Mapping):
        raise ValueError(f"rates: expected a mapping condition -> rate or name -> rates, got {type(rates).__name__}")
    single = not (rates and all(isinstance(v, Mapping) for v in rates.values()))
    series = {str(k): dict(v) for k, v in _per_policy(rates, "rates", single).items()}
    ivs = _per_policy(intervals, "intervals", single)
    regimes = _per_policy(regime, "regime", single)
    if threshold is not None and not (_finite(threshold) and 0.0 < float(threshold) < 1.0):
        raise ValueError(f"threshold: expected a fraction in (0, 1), got {threshold!r}")
    if not (_finite(sufficient_ratio) and 0.0 < float(sufficient_ratio) <= 1.0):
        raise ValueError(f"sufficient_ratio: expected a number in (0, 1], got {sufficient_ratio!r}")
    for name, r in regimes.items():
        if r is not None and r not in REGIMES:
            raise ValueError(f"regime: expected one of {list(REGIMES)}, got {r!r}" + (f" for {name!r}" if name else ""))
    pairs = {
        name: [p for p in corruption_pairs(r) if _finite(r[p[1]]) and _finite(r[p[2]])] for name, r in series.items()
    }
    if not any(pairs.values()):
        raise ValueError(
            "rates: expected at least one pair blackout_third/blackout_wrist, gray_third/gray_wrist or "
            f"blur_third_<s>/blur_wrist_<s>, got conditions {sorted({c for r in series.values() for c in r})}"
        )
    for name, r in series.items():
        if name not in regimes and all(_finite(r.get(c)) for c in ("clean", "blackout_third", "blackout_wrist")):
            regimes[name] = regime_of(r["clean"], r["blackout_third"], r["blackout_wrist"], sufficient_ratio)
    if single:
        fig, axes = _figure(10.0, 4.8, 1, 2, width_ratios=[1, 1.15])
    else:  # the legend (one row per policy) goes right of the square map, wide enough for the regime labels
        legend_cols = 1 + len(series) // 22
        fig, axes = _figure(5.6 + 2.6 * legend_cols, 5.6)
    ax = axes[0, 0]
    clean0 = series.get("", {}).get("clean") if single else None
    if threshold is not None:
        thr = float(threshold)
    elif single and _finite(clean0):
        thr = float(sufficient_ratio) * float(clean0)
    else:
        thr = float(sufficient_ratio)
    ax.axvline(100 * thr, color="0.7", lw=0.8, ls="--")
    ax.axhline(100 * thr, color="0.7", lw=0.8, ls="--")
    for x, y, txt, ha, va in _QUADRANTS:
        ax.text(x, y, txt, transform=ax.transAxes, ha=ha, va=va, color="0.55", fontsize=8, style="italic")
    from matplotlib.lines import Line2D

    handles = []  # one policy: its regime goes into the title
    for i, (name, r) in enumerate(series.items()):
        st = _series(i)
        _draw_policy_on_map(ax, r, pairs[name], ivs.get(name) or {}, st["color"], st["ls"])
        if not single:
            extra = f" ({regimes[name]})" if regimes.get(name) else ("" if pairs[name] else " (no view interventions)")
            handles.append(Line2D([], [], color=st["color"], marker="o", ls=st["ls"], label=name + extra))
    kinds = {lab.split(" ")[0] for ps in pairs.values() for lab, _, _ in ps}
    handles += [Line2D([], [], color="0.4", marker=m, ls="", label=k) for k, m in _KIND_MARKERS.items() if k in kinds]
    handles.append(Line2D([], [], color="0.4", marker="*", ls="", markersize=10, label="clean (reference)"))
    ax.set_xlim(-3, 103)
    ax.set_ylim(-3, 103)
    ax.set_aspect("equal")
    ax.set_xlabel("success (%), third-person view corrupted")
    ax.set_ylabel("success (%), wrist view corrupted")
    ax.grid(alpha=0.3)
    if single:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4), fontsize=7)
        _draw_intervention_bars(axes[0, 1], series[""], pairs[""], ivs.get("") or {})
    else:
        fig.legend(handles=handles, loc="outside right upper", ncols=legend_cols, fontsize=7)
    heading = [title] if title else []
    if single and regimes.get(""):
        heading.append(f"regime: {regimes['']}")
    if heading:
        fig.suptitle(" | ".join(heading), fontsize=10)
    return _save(fig, path)


def _errs(value: float, iv: Interval | None) -> list[list[float]] | None:
    """Error-bar extents in percent (``[[below], [above]]``) of an interval around ``value``."""
    if iv is None:
        return None
    return [[max(100 * (value - iv[0]), 0.0)], [max(100 * (iv[1] - value), 0.0)]]


def _draw_policy_on_map(
    ax: Any,
    rates: Mapping[str, float],
    pairs: list[tuple[str, str, str]],
    ivs: Mapping[str, Any],
    color: Any,
    ls: str = "-",
) -> None:
    blur = [(float(rates[t]), float(rates[w])) for lab, t, w in pairs if lab.startswith("blur")]
    if len(blur) > 1:
        ax.plot([100 * x for x, _ in blur], [100 * y for _, y in blur], ls=ls, color=color, lw=1.0, alpha=0.6)
    for lab, t, w in pairs:
        x, y = float(rates[t]), float(rates[w])
        xe, ye = _errs(x, _interval(ivs.get(t))), _errs(y, _interval(ivs.get(w)))
        if xe or ye:
            ax.errorbar([100 * x], [100 * y], xerr=xe, yerr=ye, fmt="none", ecolor=color, alpha=0.45, lw=1, zorder=3)
        marker = _KIND_MARKERS[lab.split(" ")[0]]
        ax.scatter([100 * x], [100 * y], marker=marker, s=55, color=color, edgecolor="black", linewidth=0.5, zorder=4)
        if lab.startswith("blur"):
            ax.annotate(lab.split(" ", 1)[1], (100 * x, 100 * y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    if pairs and _finite(rates.get("clean")):
        c = 100 * float(rates["clean"])
        ax.scatter([c], [c], marker="*", s=130, color=color, edgecolor="black", linewidth=0.5, zorder=5)


def _draw_intervention_bars(
    ax: Any, rates: Mapping[str, float], pairs: list[tuple[str, str, str]], ivs: Mapping[str, Any]
) -> None:
    """Fig. 2 (a, b): success with only the wrist view / only the third view left, per intervention."""
    import numpy as np

    x = np.arange(len(pairs))
    width = 0.38
    for k, (side, color, label) in enumerate(
        ((1, "tab:blue", "third-person corrupted (wrist left)"), (2, "tab:red", "wrist corrupted (third left)"))
    ):
        vals = [float(rates[p[side]]) for p in pairs]
        errs = [_errs(v, _interval(ivs.get(p[side]))) or [[0.0], [0.0]] for v, p in zip(vals, pairs, strict=True)]
        yerr = np.array([[e[0][0] for e in errs], [e[1][0] for e in errs]])
        ax.bar(x + (k - 0.5) * width, [100 * v for v in vals], width, color=color, alpha=0.8, label=label)
        ax.errorbar(x + (k - 0.5) * width, [100 * v for v in vals], yerr=yerr, fmt="none", ecolor="black", lw=0.8)
    if _finite(rates.get("clean")):
        c = 100 * float(rates["clean"])
        ax.axhline(c, color="black", lw=1.0, ls="--", label=f"clean ({c:.1f}%)")
        iv = _interval(ivs.get("clean"))
        if iv is not None:
            ax.axhspan(100 * iv[0], 100 * iv[1], color="0.5", alpha=0.15, lw=0, zorder=0)
    ax.set_xticks(x, [p[0] for p in pairs], fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, loc="upper right")


# ---------------------------------------------------------------------------------------------- curves
def _histories(history: Any) -> tuple[dict[str, list[Mapping[str, Any]]], bool]:
    """Validate and sort ``history`` (one policy's sequence or ``name -> sequence``); returns (by name, single)."""
    single = not isinstance(history, Mapping)
    named = {"": history} if single else dict(history)
    # a ClosedLoopEvalCallback's history (EvalPoint entries) is read in its dict form
    named = {n: [h.to_dict() if isinstance(h, EvalPoint) else h for h in hist] for n, hist in named.items()}
    if not named or any(not h for h in named.values()):
        raise ValueError("history: expected at least one evaluation, got an empty sequence")
    out = {}
    for name, hist in named.items():
        where = "history" if single else f"history[{name!r}]"
        for i, h in enumerate(hist):
            if not isinstance(h, Mapping) or "step" not in h or not isinstance(h.get("rates"), Mapping):
                keys = sorted(h) if isinstance(h, Mapping) else type(h).__name__
                raise ValueError(f"{where}[{i}]: expected keys 'step' and 'rates' (a mapping), got keys {keys}")
        out[str(name)] = sorted(hist, key=lambda h: int(h["step"]))
    return out, single


def _curve(hist: Sequence[Mapping[str, Any]], key: str) -> list[tuple[int, float, Interval | None]]:
    """``(step, value, interval)`` of ``key`` over the evaluations where it is finite."""
    pts = []
    for h in hist:
        if key == "collapse_index":
            v, iv = h.get("collapse_index"), h.get("collapse_index_interval")
        else:
            v, iv = h["rates"].get(key), (h.get("intervals") or {}).get(key)
        if _finite(v):
            pts.append((int(h["step"]), float(v), _interval(iv)))
    return pts


def _draw_curve(ax: Any, pts: list[tuple[int, float, Interval | None]], scale: float, **style: Any) -> None:
    steps = [p[0] for p in pts]
    style.setdefault("marker", "o")
    (line,) = ax.plot(steps, [scale * p[1] for p in pts], ms=3, **style)
    band = [(s, iv) for s, _, iv in pts if iv is not None]
    if band:
        ax.fill_between(
            [s for s, _ in band],
            [scale * iv[0] for _, iv in band],
            [scale * iv[1] for _, iv in band],
            color=line.get_color(),
            alpha=0.15,
            lw=0,
        )


def _style_panel(ax: Any, key: str, success: bool) -> None:
    if success:
        ax.set_ylim(-3, 103)
        ax.set_ylabel("success (%)", fontsize=8)
    elif key == "collapse_index" or key.endswith("collapse_index"):
        ax.axhline(0.0, color="0.6", lw=0.8, ls="--")
        ax.set_ylabel("collapse index", fontsize=8)
    elif key.endswith("share_third"):
        ax.axhline(0.5, color="0.6", lw=0.8, ls="--")
        ax.set_ylim(-0.03, 1.03)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("step", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)


def plot_curves(
    history: Sequence[Mapping[str, Any] | EvalPoint] | Mapping[str, Sequence[Mapping[str, Any] | EvalPoint]],
    path: str | Path,
    *,
    keys: Sequence[str] | None = None,
    title: str | None = None,
    ncols: int = 3,
) -> Path:
    """Write success per condition (and other diagnostics) against the training step as a PNG.

    An evaluation is ``{"step": int, "rates": {key: value}}`` with optional ``"intervals": {key: (lo, hi)}``,
    ``"collapse_index"`` (float) and ``"collapse_index_interval"`` ((lo, hi)), or a
    :class:`~lightning_vrob.metrics.EvalPoint` (``ClosedLoopEvalCallback.history``). Keys naming a condition (or
    ``val/rollout/<condition>/success``) are success fractions, drawn in percent; other keys (e.g.
    ``val/probe/grad_share_third``) are drawn as they are. Intervals are drawn as bands.

    One policy (``history`` a sequence) gets one panel with every success curve, one for the collapse index and
    one per other key; several policies (``history`` a mapping name -> sequence) get one panel per key with a
    line (colour) per policy.

    Args:
        history: one policy's evaluations, or ``policy name -> evaluations``; sorted by step here.
        path: output file (parents are created).
        keys: keys of ``rates`` to draw, in order (None: every key seen); ``collapse_index`` is always drawn
            when known.
        title: figure title.
        ncols: panels per row.

    Returns:
        The path written (a figure saying "no data to plot" when no key has a finite value).

    Raises:
        ValueError: ``history`` (or a policy's) is empty, an entry lacks ``step``/``rates``, or ``ncols`` is
            not a positive int.

    Example:
        >>> import tempfile, os
        >>> h = [{"step": 100, "rates": {"clean": 0.2}, "intervals": {"clean": (0.1, 0.4)}},
        ...      {"step": 200, "rates": {"clean": 0.6}}]
        >>> plot_curves(h, os.path.join(tempfile.mkdtemp(), "curves.png")).suffix
        '.png'
    """
    if not is_int(ncols, 1):
        raise ValueError(f"ncols: expected a positive int, got {ncols!r}")
    named, single = _histories(history)
    if keys is None:
        seen: dict[str, None] = {}
        for hist in named.values():
            for h in hist:
                seen.update(dict.fromkeys(str(k) for k in h["rates"]))
        keys = list(seen)
    keys = [*(k for k in keys if k != "collapse_index"), "collapse_index"]
    curves = {k: {n: _curve(h, k) for n, h in named.items()} for k in keys}
    curves = {k: {n: c for n, c in v.items() if c} for k, v in curves.items()}
    present = [k for k in keys if curves[k]]
    if single:
        success = [k for k in present if _is_success(k)]
        panels: list[tuple[str, list[str]]] = [("success", success)] if success else []
        panels += [(k, [k]) for k in present if k not in success]
    else:
        panels = [(k, [k]) for k in present]
    if not panels:
        fig, axes = _figure(5, 2)
        axes[0, 0].axis("off")
        axes[0, 0].text(0.5, 0.5, "no data to plot", ha="center", va="center")
        return _save(fig, path)
    cols = min(ncols, len(panels)) if not single else min(2, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = _figure(4.6 * cols + (1.5 if single else 0), 3.2 * rows + 0.5, rows, cols)
    names = list(named)
    for j, ax in enumerate(axes.flat):
        if j >= len(panels):
            ax.axis("off")
            continue
        panel, panel_keys = panels[j]
        for k in panel_keys:
            pct = 100.0 if _is_success(k) else 1.0
            for n, pts in curves[k].items():
                if single and k == "collapse_index":
                    _draw_curve(ax, pts, pct, color="tab:purple", label=k)
                elif single:
                    style = "-" if k == "clean" else ("--" if _kind(k) in _KIND_MARKERS else "-.")
                    _draw_curve(ax, pts, pct, ls=style, label=k)
                else:
                    _draw_curve(ax, pts, pct, label=n, **_series(names.index(n)))
        _style_panel(ax, panel, panel == "success" or _is_success(panel))
        ax.set_title("closed-loop success" if panel == "success" else panel, fontsize=9)
        if single and panel == "success":
            ax.legend(fontsize=7, ncol=2, loc="best")
    if not single:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], label=n, **_series(i)) for i, n in enumerate(names)]
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(names), 6), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------- probe scatter
def plot_probe_scatter(
    points: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    metrics: Sequence[str] | None = None,
    correlations: Mapping[str, Mapping[str, float]] | None = None,
    y: str = "reliance",
    y_label: str = "closed-loop reliance (S(bo_wrist) - S(bo_third)) / S(clean)",
    title: str | None = None,
) -> Path:
    """Scatter an offline probe metric (x) against the closed-loop reliance (y), one point per checkpoint.

    Args:
        points: one mapping per checkpoint with ``run``, ``step``, ``y`` (and optional ``<y>_lo``/``<y>_hi``,
            drawn as error bars) and the probe metrics.
        path: output file (parents are created).
        metrics: the probe metrics, one panel each (None: every ``val/probe/*`` key in ``points``).
        correlations: ``metric -> {"rho", "lo", "hi", "n"}`` printed in the panel titles (e.g. from
            :func:`lightning_vrob.report.probe_rollout_correlation`).
        y: the key of the closed-loop value.
        y_label: its axis label.
        title: figure title.

    Returns:
        The path written.

    Raises:
        ValueError: no point has a finite ``y`` and a finite value of one of ``metrics``.

    Example:
        >>> import tempfile, os
        >>> pts = [{"run": "a", "step": s, "reliance": r, "val/probe/d_mean": d}
        ...        for s, r, d in ((1, 0.1, 0.2), (2, 0.5, 0.4), (3, 0.4, 0.9))]
        >>> plot_probe_scatter(pts, os.path.join(tempfile.mkdtemp(), "s.png")).suffix
        '.png'
    """
    if metrics is None:
        metrics = sorted({str(k) for p in points for k in p if str(k).startswith("val/probe/")})
    panels = {m: [p for p in points if _finite(p.get(y)) and _finite(p.get(m))] for m in metrics}
    panels = {m: ps for m, ps in panels.items() if ps}
    if not panels:
        raise ValueError(
            f"points: expected at least one checkpoint with a finite {y!r} and one of {list(metrics)}, "
            f"got {len(points)} point(s)"
        )
    runs = list(dict.fromkeys(str(p.get("run", "")) for ps in panels.values() for p in ps))
    fig, axes = _figure(4.4 * len(panels), 4.2, 1, len(panels))
    for ax, (m, ps) in zip(axes[0], panels.items(), strict=True):
        for i, run in enumerate(runs):
            mine = [p for p in ps if str(p.get("run", "")) == run]
            if not mine:
                continue
            xs, ys = [float(p[m]) for p in mine], [float(p[y]) for p in mine]
            lo, hi = [p.get(f"{y}_lo") for p in mine], [p.get(f"{y}_hi") for p in mine]
            st = _series(i)
            if all(_finite(v) for v in lo + hi):
                yerr = [[max(b - float(a), 0.0) for a, b in zip(lo, ys, strict=True)]]
                yerr.append([max(float(a) - b, 0.0) for a, b in zip(hi, ys, strict=True)])
                ax.errorbar(xs, ys, yerr=yerr, fmt="none", ecolor=st["color"], alpha=0.4, lw=0.8)
            ax.scatter(
                xs,
                ys,
                color=st["color"],
                marker=st["marker"],
                edgecolor="black",
                linewidth=0.4,
                s=30,
                label=run or None,
                zorder=3,
            )
            for p, xv, yv in zip(mine, xs, ys, strict=True):
                ax.annotate(str(p.get("step", "")), (xv, yv), textcoords="offset points", xytext=(3, 3), fontsize=6)
        c = (correlations or {}).get(m)
        head = m
        if c:
            head += (
                f"\nSpearman rho {float(c['rho']):+.2f} [{float(c['lo']):+.2f}, {float(c['hi']):+.2f}], n={int(c['n'])}"
            )
        ax.set_title(head, fontsize=8)
        ax.set_xlabel(m, fontsize=8)
        ax.set_ylabel(y_label, fontsize=7)
        ax.axhline(0.0, color="0.7", lw=0.8, ls="--")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    if any(runs):  # one legend for all panels, outside them: with a dozen runs it would hide points
        seen: dict[str, Any] = {}
        for ax in axes[0]:
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                seen.setdefault(lab, h)
        fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncols=min(len(seen), 7), fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------- Table 1
def plot_success_profile(
    rates: Mapping[str, Mapping[str, float]],
    path: str | Path,
    *,
    intervals: Mapping[str, Mapping[str, Interval]] | None = None,
    columns: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Success per column for several policies, side by side with interval bars (Table 1 as a figure).

    Args:
        rates: ``policy -> {column: success fraction}`` (e.g. Original, the seven axes, Total); missing or nan
            cells are left empty.
        path: output file (parents are created).
        intervals: ``policy -> {column: (lo, hi)}`` fractions, drawn as error bars (e.g. 95 % Wilson).
        columns: the columns in order (None: every column any policy has, in first-seen order).
        title: figure title.

    Returns:
        The path written.

    Raises:
        ValueError: ``rates`` is empty, a policy's rates are not a mapping, or no cell is finite.

    Example:
        >>> import tempfile, os
        >>> r = {"SFT": {"Camera": 0.6, "Total": 0.48}, "Swap": {"Camera": 0.72, "Total": 0.56}}
        >>> plot_success_profile(r, os.path.join(tempfile.mkdtemp(), "t.png")).suffix
        '.png'
    """
    import numpy as np

    if not isinstance(rates, Mapping) or not rates:
        raise ValueError(f"rates: expected a non-empty mapping policy -> {{column: rate}}, got {rates!r}")
    for name, row in rates.items():
        if not isinstance(row, Mapping):
            raise ValueError(f"rates[{name!r}]: expected a mapping column -> rate, got {row!r}")
    if columns is None:
        columns = list(dict.fromkeys(str(c) for row in rates.values() for c in row))
    cols = list(columns)
    if not any(_finite(row.get(c)) for row in rates.values() for c in cols):
        raise ValueError(f"rates: expected at least one finite rate in the columns {cols}, got none")
    ivs = intervals or {}
    n = len(rates)
    width = 0.8 / n
    x = np.arange(len(cols))
    # ~0.14 in per bar, capped: 9 columns x 16 runs is 22 in wide, readable at full size and in one image
    fig, axes = _figure(min(24.0, max(6.0, 0.14 * len(cols) * max(n, 2) + 2.0)), 3.8 + 0.15 * (n // 8))
    ax = axes[0, 0]
    for i, (name, row) in enumerate(rates.items()):
        xs = x + (i - (n - 1) / 2) * width
        vals = [float(row[c]) if _finite(row.get(c)) else math.nan for c in cols]
        hatch = _SERIES_HATCHES[_cycle(i)]  # colour repeats past ten runs (see _series)
        ax.bar(xs, [100 * v for v in vals], width, color=_color(i), alpha=0.85, hatch=hatch, label=str(name))
        errs = [
            _errs(v, _interval(ivs.get(name, {}).get(c))) if _finite(v) else None
            for v, c in zip(vals, cols, strict=True)
        ]
        keep = [k for k, e in enumerate(errs) if e is not None]
        if keep:
            yerr = np.array([[errs[k][0][0] for k in keep], [errs[k][1][0] for k in keep]])  # type: ignore[index]
            ax.errorbar(xs[keep], [100 * vals[k] for k in keep], yerr=yerr, fmt="none", ecolor="black", lw=0.8)
    ax.set_xticks(x, cols, fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.grid(alpha=0.3, axis="y")
    if n <= 4:
        ax.legend(fontsize=7, loc="upper right", ncols=n)
    else:  # outside, so that it never hides a bar
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=min(n, 8), fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)
