"""PNG plots of view-reliance diagnostics (matplotlib, Agg canvas; the global backend is left alone).

- :func:`plot_reliance_map`: the paper's two-dimensional view-reliance map (Fig. 4): success under
  third-person-view corruption on the horizontal axis, under wrist-view corruption on the vertical
  axis; one point for black-out and a line through the graded-blur strengths. The quadrants are the
  regimes of :func:`lightning_vrob.metrics.regime` (lower right: wrist-dominant; upper left:
  third-dominant; upper right: either sufficient; lower left: both needed).
- :func:`plot_curves`: success per condition against the training step, one point per evaluated
  checkpoint (paper Fig. 2c), with the collapse index in a second panel when it is known.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lightning_vrob.metrics import DEFAULT_SUFFICIENT_RATIO, REGIMES, reliance_map


def _figure(
    width: float, height: float, nrows: int = 1, height_ratios: Sequence[float] | None = None
) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, squeeze=False, height_ratios=height_ratios)[:, 0]
    return fig, axes


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def plot_reliance_map(
    rates: Mapping[str, float],
    path: str | Path,
    *,
    title: str | None = None,
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
    regime: str | None = None,
) -> Path:
    """Write the view-reliance map of one evaluation as a PNG.

    Args:
        rates: ``condition -> success rate`` (pooled); uses ``clean``, ``blackout_third``/``blackout_wrist``
            and every ``blur_third_<s>``/``blur_wrist_<s>`` pair present.
        path: output file (parents are created).
        title: figure title.
        sufficient_ratio: draws the regime boundaries at ``sufficient_ratio * S(clean)`` when ``clean`` is known.
        regime: regime name to print in the corner (e.g. from :func:`lightning_vrob.metrics.regime`).

    Returns:
        The path written.

    Raises:
        ValueError: ``rates`` holds no corruption pair to plot, or ``regime`` is not a regime name.

    Example:
        >>> import tempfile, os
        >>> p = plot_reliance_map({"clean": 0.9, "blackout_third": 0.85, "blackout_wrist": 0.0},
        ...                       os.path.join(tempfile.mkdtemp(), "map.png"))
        >>> p.stat().st_size > 0
        True
    """
    points = reliance_map(rates)
    if not points:
        raise ValueError(
            "rates: expected at least one pair blackout_third/blackout_wrist or blur_third_<s>/blur_wrist_<s>, "
            f"got conditions {sorted(rates)}"
        )
    if regime is not None and regime not in REGIMES:
        raise ValueError(f"regime: expected one of {list(REGIMES)}, got {regime!r}")
    fig, (ax,) = _figure(5.0, 5.0)
    clean = rates.get("clean")
    if clean is not None and math.isfinite(float(clean)):
        thr = sufficient_ratio * float(clean)
        ax.axvline(thr, color="0.7", lw=0.8, ls="--")
        ax.axhline(thr, color="0.7", lw=0.8, ls="--")
        ax.scatter([clean], [clean], marker="*", s=140, color="black", zorder=4, label=f"clean ({clean:.2f})")
    for x, y, txt, ha, va in (
        (0.02, 0.02, "both needed", "left", "bottom"),
        (0.98, 0.02, "wrist dominant", "right", "bottom"),
        (0.02, 0.98, "third dominant", "left", "top"),
        (0.98, 0.98, "either sufficient", "right", "top"),
    ):
        ax.text(x, y, txt, transform=ax.transAxes, ha=ha, va=va, color="0.55", fontsize=8)
    blackout = [p for p in points if p[0] == "blackout"]
    blur = [p for p in points if p[0] != "blackout"]
    if blackout:
        _, x, y = blackout[0]
        ax.scatter([x], [y], marker="s", s=70, color="tab:red", zorder=5, label=f"black-out ({x:.2f}, {y:.2f})")
    if blur:
        xs, ys = [p[1] for p in blur], [p[2] for p in blur]
        ax.plot(xs, ys, "-o", color="tab:blue", zorder=3, label="graded blur")
        for label, x, y in blur:
            ax.annotate(label.split(" ", 1)[1], (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlim(-0.03, 1.03)
    ax.set_ylim(-0.03, 1.03)
    ax.set_aspect("equal")
    ax.set_xlabel("success, third-person view corrupted")
    ax.set_ylabel("success, wrist view corrupted")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8, framealpha=0.8)
    if title or regime:
        ax.set_title(" | ".join(t for t in (title, regime and f"regime: {regime}") if t), fontsize=10)
    return _save(fig, path)


def plot_curves(
    history: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    conditions: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Write success per condition against the training step (one point per evaluation) as a PNG.

    Args:
        history: one entry per evaluation, ``{"step": int, "rates": {condition: rate}}`` with optional
            ``"collapse_index"`` (float); entries are sorted by step.
        path: output file (parents are created).
        conditions: conditions to draw, in order (None: every condition seen in ``history``).
        title: figure title.

    Returns:
        The path written.

    Raises:
        ValueError: ``history`` is empty or an entry lacks ``step``/``rates``.

    Example:
        >>> import tempfile, os
        >>> h = [{"step": 100, "rates": {"clean": 0.2}}, {"step": 200, "rates": {"clean": 0.6}}]
        >>> plot_curves(h, os.path.join(tempfile.mkdtemp(), "curves.png")).suffix
        '.png'
    """
    if not history:
        raise ValueError("history: expected at least one evaluation, got an empty sequence")
    for i, h in enumerate(history):
        if "step" not in h or not isinstance(h.get("rates"), Mapping):
            raise ValueError(f"history[{i}]: expected keys 'step' and 'rates' (a mapping), got keys {sorted(h)}")
    hist = sorted(history, key=lambda h: int(h["step"]))
    if conditions is None:
        seen: dict[str, None] = {}
        for h in hist:
            seen.update(dict.fromkeys(h["rates"]))
        conditions = list(seen)
    has_ci = any(_finite(h.get("collapse_index")) for h in hist)
    fig, axes = _figure(7.0, 6.0 if has_ci else 4.5, nrows=2 if has_ci else 1, height_ratios=[3, 1] if has_ci else None)
    ax = axes[0]
    for cond in conditions:
        pts = [(int(h["step"]), float(h["rates"][cond])) for h in hist if _finite(h["rates"].get(cond))]
        if pts:
            style = "-" if cond == "clean" else ("--" if cond.startswith(("blackout", "blur")) else "-.")
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, marker="o", ms=3, label=cond)
    ax.set_ylim(-0.03, 1.03)
    ax.set_ylabel("success rate")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    if title:
        ax.set_title(title, fontsize=10)
    if has_ci:
        pts = [(int(h["step"]), float(h["collapse_index"])) for h in hist if _finite(h.get("collapse_index"))]
        axes[1].axhline(0.0, color="0.7", lw=0.8)
        axes[1].plot([p[0] for p in pts], [p[1] for p in pts], "-o", ms=3, color="tab:purple")
        axes[1].set_ylabel("collapse index")
        axes[1].set_ylim(-1.1, 1.1)
        axes[1].grid(alpha=0.3)
        axes[1].set_xlabel("step")
    else:
        ax.set_xlabel("step")
    return _save(fig, path)


def _finite(x: Any) -> bool:
    try:
        return x is not None and math.isfinite(float(x))
    except (TypeError, ValueError):
        return False
