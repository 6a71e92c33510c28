"""Reliance diagnostics: condition naming, collapse index (with its paired-bootstrap interval), regime, map."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from lightning_vrob.conditions import DEFAULT_BLUR_STRENGTHS, REMOVAL_KINDS, format_strength, intervention_names
from lightning_vrob.conditions import parse_condition as _parse_condition

REGIMES: tuple[str, str, str, str] = ("both_needed", "wrist_dominant", "third_dominant", "either_sufficient")
"""Reliance regimes; the position is the numeric code logged as ``val/view/regime``."""

REGIME_CODES: dict[str, int] = {name: i for i, name in enumerate(REGIMES)}
"""``{"both_needed": 0, "wrist_dominant": 1, "third_dominant": 2, "either_sufficient": 3}``."""

DEFAULT_SUFFICIENT_RATIO: float = 0.5
"""A view is *sufficient* when success with the other view blacked out is at least this fraction of clean."""


def intervention_conditions(blur_strengths: Sequence[float] = DEFAULT_BLUR_STRENGTHS) -> tuple[str, ...]:
    """Names of the view-intervention conditions: both black-outs, then graded blur of each view.

    :func:`lightning_vrob.conditions.intervention_names` without the gray-outs (kept for its callers).

    Raises:
        ValueError: a strength is not a finite number >= 0.

    Example:
        >>> intervention_conditions((0, 6))
        ('blackout_third', 'blackout_wrist', 'blur_third_0', 'blur_wrist_0', 'blur_third_6', 'blur_wrist_6')
    """
    try:
        return intervention_names(blur_strengths)
    except ValueError as err:
        bad = next((s for s in blur_strengths if not _is_strength(s)), None)
        raise ValueError(f"blur_strengths: expected finite numbers >= 0, got {bad!r}") from err


def _is_strength(s: Any) -> bool:
    try:
        format_strength(s)
    except ValueError:
        return False
    return True


def parse_condition(condition: str) -> tuple[str, str | None, float | None]:
    """``(kind, view, strength)`` of a condition name: :func:`lightning_vrob.conditions.parse_condition` as a tuple.

    ``kind`` is ``"clean"``, ``"shift"`` (one of :data:`SHIFT_AXES`), ``"official"``, ``"blackout"``, ``"gray"``,
    ``"swap"`` or ``"blur"``.

    Raises:
        ValueError: the name is none of the public condition names.

    Example:
        >>> parse_condition("blur_wrist_6")
        ('blur', 'wrist', 6.0)
    """
    c = _parse_condition(condition)
    return c.kind, c.view, c.strength


def rollout_metric_name(condition: str, suite: str | None = None) -> str:
    """Logged name of a success rate: ``val/rollout/<condition>/success`` (pooled over suites) or
    ``val/rollout/<condition>/<suite>/success`` (one suite)."""
    return f"val/rollout/{condition}/success" if suite is None else f"val/rollout/{condition}/{suite}/success"


# ---------------------------------------------------------------------------------------------- reliance
def _check_rate(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or v > 1.0:
        raise ValueError(f"{name}: expected a success rate in [0, 1], got {value!r}")
    return v


def collapse_index(s_clean: float, s_blackout_third: float, s_blackout_wrist: float, eps: float = 1e-6) -> float:
    """``(S(blackout_third) - S(blackout_wrist)) / max(S(clean), eps)``.

    ``+1``: works without the third view, fails without the wrist view (wrist-dominant collapse); ``-1``: the
    mirror image (third-dominant); ``0``: black-out of either view costs the same (both needed, or either
    sufficient: read :func:`regime` beside it). Values beyond ``[-1, 1]`` mean a black-out *raised* success
    above clean (noise at small episode counts).

    Args:
        s_clean: success rate with both views intact.
        s_blackout_third: success rate with the third-person view blacked out (only the wrist view left).
        s_blackout_wrist: success rate with the wrist view blacked out (only the third view left).
        eps: floor of the denominator, so a policy with zero clean success gives a finite value.

    Raises:
        ValueError: a rate is outside ``[0, 1]`` or ``eps`` is not positive.

    Example:
        >>> collapse_index(0.9, 0.9, 0.0)
        1.0
        >>> round(collapse_index(0.8, 0.1, 0.5), 6)
        -0.5
    """
    if not (isinstance(eps, (int, float)) and eps > 0):
        raise ValueError(f"eps: expected a positive number, got {eps!r}")
    c = _check_rate("s_clean", s_clean)
    t = _check_rate("s_blackout_third", s_blackout_third)
    w = _check_rate("s_blackout_wrist", s_blackout_wrist)
    return (t - w) / max(c, float(eps))


def regime(
    s_clean: float,
    s_blackout_third: float,
    s_blackout_wrist: float,
    sufficient_ratio: float = DEFAULT_SUFFICIENT_RATIO,
) -> str:
    """Reliance regime from black-out success rates (the quadrants of the paper's reliance map).

    A view is **sufficient** when the policy, with the *other* view blacked out, keeps at least
    ``sufficient_ratio`` of its clean success and succeeds at all: the wrist view is sufficient iff
    ``S(blackout_third) >= sufficient_ratio * S(clean)`` and ``S(blackout_third) > 0`` (the third view
    likewise with ``S(blackout_wrist)``). Then

    ============================  ====================
    wrist sufficient / third      regime (code)
    ============================  ====================
    no / no                       ``both_needed`` (0)
    yes / no                      ``wrist_dominant`` (1)
    no / yes                      ``third_dominant`` (2)
    yes / yes                     ``either_sufficient`` (3)
    ============================  ====================

    The default ratio 0.5 puts the paper's policies where the paper reads them. Paper numbers (LIBERO-Object
    black-outs): Direct AT keeps 98.8% without the third view and 0.0% without the wrist view (Sec. 3):
    wrist-dominant for any clean rate; SFT->AT 8.4% / 0.0% (Sec. 5.2; four-suite clean 97.8%): both-needed;
    Table 7 at 3k steps, ``3rd-only-AT`` (clean 93.4%, third blacked out 88.0%, wrist blacked out 0.0%):
    wrist-dominant, and ``wrist-only-AT`` (clean 49.2%, third blacked out 0.0%, wrist blacked out 50.0%):
    third-dominant. The paper reports SFT failing and SFT->Swap succeeding with either view removed, without
    numbers here: both-needed and either-sufficient. A policy with zero success everywhere is ``both_needed``
    (no view suffices): check clean success beside it.

    Args:
        s_clean: success rate with both views.
        s_blackout_third: success rate with the third-person view blacked out.
        s_blackout_wrist: success rate with the wrist view blacked out.
        sufficient_ratio: fraction of clean success a single view must keep to count as sufficient.

    Raises:
        ValueError: a rate is outside ``[0, 1]`` or ``sufficient_ratio`` is outside ``(0, 1]``.

    Example:
        >>> regime(0.95, 0.93, 0.0)
        'wrist_dominant'
        >>> regime(0.95, 0.9, 0.85), regime(0.95, 0.08, 0.0)
        ('either_sufficient', 'both_needed')
    """
    if isinstance(sufficient_ratio, bool) or not (0.0 < float(sufficient_ratio) <= 1.0):
        raise ValueError(f"sufficient_ratio: expected a number in (0, 1], got {sufficient_ratio!r}")
    c = _check_rate("s_clean", s_clean)
    t = _check_rate("s_blackout_third", s_blackout_third)
    w = _check_rate("s_blackout_wrist", s_blackout_wrist)
    floor = float(sufficient_ratio) * c
    wrist_ok = t > 0.0 and t >= floor
    third_ok = w > 0.0 and w >= floor
    if wrist_ok and third_ok:
        return "either_sufficient"
    if wrist_ok:
        return "wrist_dominant"
    if third_ok:
        return "third_dominant"
    return "both_needed"


def regime_code(name: str) -> int:
    """Numeric code of a regime name (see :data:`REGIME_CODES`).

    Raises:
        ValueError: unknown name.
    """
    if name not in REGIME_CODES:
        raise ValueError(f"name: expected one of {list(REGIMES)}, got {name!r}")
    return REGIME_CODES[name]


def regime_name(code: int | float) -> str:
    """Regime name of a numeric code (inverse of :func:`regime_code`; accepts the float a CSV holds).

    Raises:
        ValueError: the code is not one of 0, 1, 2, 3.
    """
    c = float(code)
    if not c.is_integer() or not 0 <= int(c) < len(REGIMES):
        raise ValueError(f"code: expected one of 0..{len(REGIMES) - 1}, got {code!r}")
    return REGIMES[int(c)]


def reliance_map(
    rates: Mapping[str, float], blur_strengths: Sequence[float] | None = None
) -> list[tuple[str, float, float]]:
    """Points of the reliance map: ``(label, S(third-side corruption), S(wrist-side corruption))``.

    One point per removal kind (black-out, gray-out, substitution) and one per blur strength, for the pairs present in
    ``rates`` (a mapping ``condition -> success rate``). ``blur_strengths`` None: every strength found in ``rates``,
    ascending.

    Example:
        >>> reliance_map({"blackout_third": 0.9, "blackout_wrist": 0.1, "blur_third_6": 0.8, "blur_wrist_6": 0.3})
        [('blackout', 0.9, 0.1), ('blur 6', 0.8, 0.3)]
    """
    points: list[tuple[str, float, float]] = []
    for kind in REMOVAL_KINDS:
        if f"{kind}_third" in rates and f"{kind}_wrist" in rates:
            points.append((kind, float(rates[f"{kind}_third"]), float(rates[f"{kind}_wrist"])))
    if blur_strengths is None:
        found = set()
        for cond in rates:
            try:
                c = _parse_condition(cond)
            except ValueError:
                continue  # e.g. "shift_total"
            if c.kind == "blur":
                found.add(c.strength)
        blur_strengths = sorted(found)
    for s in blur_strengths:
        s_txt = format_strength(s)
        t, w = f"blur_third_{s_txt}", f"blur_wrist_{s_txt}"
        if t in rates and w in rates:
            points.append((f"blur {s_txt}", float(rates[t]), float(rates[w])))
    return points


# ------------------------------------------------------------------------------------------- uncertainty
def collapse_index_interval(
    clean: Sequence[bool],
    blackout_third: Sequence[bool],
    blackout_wrist: Sequence[bool],
    *,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile interval of :func:`collapse_index` by a paired bootstrap over episodes.

    The three sequences are the per-episode successes of the *same* episodes (same suite, task, init state and
    seed, in the same order) under the three conditions; resampling whole episodes keeps the pairing
    (``scipy.stats.bootstrap(..., paired=True)``). Returns ``(nan, nan)`` with fewer than 2 episodes.

    Raises:
        ValueError: the sequences differ in length.
    """
    if not len(clean) == len(blackout_third) == len(blackout_wrist):
        raise ValueError(
            "clean, blackout_third, blackout_wrist: expected paired sequences of one length, got "
            f"{len(clean)}, {len(blackout_third)}, {len(blackout_wrist)}"
        )
    if len(clean) < 2:
        return math.nan, math.nan
    import numpy as np
    from scipy.stats import bootstrap

    data = tuple(np.asarray(x, dtype=float) for x in (clean, blackout_third, blackout_wrist))
    if all(np.all(d == d[0]) for d in data):  # degenerate: every resample gives the same value
        v = collapse_index(data[0][0], data[1][0], data[2][0])
        return v, v

    def stat(c: Any, t: Any, w: Any, axis: int = -1) -> Any:
        return (t.mean(axis=axis) - w.mean(axis=axis)) / np.maximum(c.mean(axis=axis), 1e-6)

    res = bootstrap(
        data,
        stat,
        paired=True,
        vectorized=True,
        n_resamples=int(resamples),
        confidence_level=float(confidence),
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)
