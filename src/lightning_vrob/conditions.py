"""Evaluation conditions: the one owner of their names (stdlib only).

A *condition* is what an episode is evaluated under:

- ``clean``;
- one of the seven LIBERO-Plus shift axes (:data:`SHIFT_AXES`), applied by the simulator
  (:mod:`lightning_vrob.sim.shifts`);
- ``liberoplus_<axis>``: the benchmark's own official variants of that axis (one LIBERO-Plus task each, named in
  the episode's ``variant``; :mod:`lightning_vrob.sim.liberoplus_env`), kept apart from the runtime shifts of the
  same axis, whose severities and draws are the library's;
- a *view intervention*, applied to the policy's observation only (:mod:`lightning_vrob.views`):
  ``blackout_<view>`` (the view replaced by zeros), ``gray_<view>`` (the view replaced by its own mean
  colour: no spatial information, but none of the out-of-distribution contrast of a black frame),
  ``swap_<view>`` (the view replaced by the same camera's frame of another task's demo at the matching time step,
  from a fixed seeded bank, :class:`lightning_vrob.sim.rollout.SubstitutionBank`: a plausible but wrong view, what
  View Swap trains against, so an in-distribution removal) and ``blur_<view>_<strength>`` (graded Gaussian blur;
  strength 0 is the identity).

Every other module parses names with :func:`parse_condition` and takes the lists from here, so a new
intervention or axis is one edit in this file (plus its implementation and registration).

Example:
    >>> parse_condition("blur_wrist_6")
    Condition(name='blur_wrist_6', kind='blur', view='wrist', strength=6.0, axis=None)
    >>> parse_condition("camera").is_shift, parse_condition("gray_third").is_view_intervention
    (True, True)
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from lightning_vrob._checks import is_real

__all__ = [
    "ALL_LIBERO_SUITES",
    "OFFICIAL_CONDITIONS",
    "REMOVAL_KINDS",
    "DEFAULT_BLUR_STRENGTHS",
    "LIBERO_SUITES",
    "SENSOR_NOISE_KINDS",
    "SHIFT_AXES",
    "VIEW_INTERVENTION_KINDS",
    "VIEW_NAMES",
    "Condition",
    "format_strength",
    "intervention_names",
    "is_official",
    "is_shift",
    "is_view_intervention",
    "parse_condition",
]

VIEW_NAMES: tuple[str, str] = ("third", "wrist")
"""The two camera names used everywhere (training batches, evaluation, logs), in a fixed order: third-person
(agentview) first, wrist second. Defined here, where it stays importable without torch; the batch contract
(:mod:`lightning_vrob.batch`) re-exports it."""

SHIFT_AXES: tuple[str, ...] = ("camera", "robot", "language", "light", "background", "noise", "layout")
"""The seven LIBERO-Plus distribution-shift axes, in the paper's table order."""

OFFICIAL_CONDITIONS: tuple[str, ...] = tuple(f"liberoplus_{a}" for a in SHIFT_AXES)
"""The conditions of LIBERO-Plus's official variants, one per axis (``liberoplus_camera``, ...)."""

VIEW_INTERVENTION_KINDS: tuple[str, ...] = ("blackout", "gray", "swap", "blur")
"""Kinds of view intervention (applied to the policy's input, never to the simulator)."""

DEFAULT_BLUR_STRENGTHS: tuple[int, ...] = (0, 6, 8)
"""Graded-blur strengths of the paper's view interventions (sigma in pixels of a 224 px frame)."""

SENSOR_NOISE_KINDS: tuple[str, ...] = ("gaussian", "motion_blur", "zoom_blur", "fog", "glass_blur")
"""LIBERO-Plus sensor-noise corruption families (``_noise_N``: 1-10 motion, 11-20 gaussian, ...)."""

LIBERO_SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
"""The four LIBERO suites the paper trains and evaluates on (and LIBERO-Plus perturbs)."""

ALL_LIBERO_SUITES: tuple[str, ...] = (*LIBERO_SUITES, "libero_90")
"""Every LIBERO suite the simulator adapter can build: :data:`LIBERO_SUITES` plus ``libero_90``."""

_VIEW_RE = re.compile(r"^(blackout|gray|swap)_([a-z]+)$")

REMOVAL_KINDS: tuple[str, ...] = ("blackout", "gray", "swap")
"""The view interventions that remove a view's information (a regime and a collapse index can be read under each)."""
_BLUR_RE = re.compile(r"^blur_([a-z]+)_(\d+(?:\.\d+)?)$")


@dataclass(frozen=True)
class Condition:
    """A parsed condition name.

    Attributes:
        name: the public name (``"blur_wrist_6"``), as logged in ``val/rollout/<name>/success``.
        kind: ``clean``, ``shift``, ``official`` or a view-intervention kind (``blackout``, ``gray``, ``swap``,
            ``blur``).
        view: the intervened view for view interventions, else None.
        strength: the blur strength for ``blur``, else None.
        axis: the shift axis for ``shift`` and ``official``, else None.
    """

    name: str
    kind: str
    view: str | None = None
    strength: float | None = None
    axis: str | None = None

    @property
    def is_shift(self) -> bool:
        """Applied by the simulator (one of :data:`SHIFT_AXES`)."""
        return self.kind == "shift"

    @property
    def is_official(self) -> bool:
        """LIBERO-Plus's own variants of an axis (``liberoplus_<axis>``), built from the benchmark's task files."""
        return self.kind == "official"

    @property
    def is_view_intervention(self) -> bool:
        """Applied to the policy's observation (black-out, gray-out, substitution, blur)."""
        return self.kind in VIEW_INTERVENTION_KINDS


def parse_condition(name: str) -> Condition:
    """Parse a public condition name.

    Raises:
        ValueError: ``name`` is none of the public names (the message lists the valid forms).
    """
    if isinstance(name, str):
        if name == "clean":
            return Condition(name, "clean")
        if name in SHIFT_AXES:
            return Condition(name, "shift", axis=name)
        if name in OFFICIAL_CONDITIONS:
            return Condition(name, "official", axis=name.removeprefix("liberoplus_"))
        m = _VIEW_RE.match(name)
        if m and m.group(2) in VIEW_NAMES:
            return Condition(name, m.group(1), m.group(2))
        m = _BLUR_RE.match(name)
        if m and m.group(1) in VIEW_NAMES:
            return Condition(name, "blur", m.group(1), float(m.group(2)))
    raise ValueError(
        f"condition: expected 'clean', a shift axis {list(SHIFT_AXES)}, 'liberoplus_<axis>', 'blackout_<view>', "
        "'gray_<view>', 'swap_<view>' or "
        f"'blur_<view>_<strength>' with view in {list(VIEW_NAMES)}, got {name!r}"
    )


def is_shift(name: str) -> bool:
    """Whether ``name`` is a valid shift-axis condition."""
    return isinstance(name, str) and name in SHIFT_AXES


def is_official(name: str) -> bool:
    """Whether ``name`` is an official-variant condition (``liberoplus_<axis>``)."""
    return isinstance(name, str) and name in OFFICIAL_CONDITIONS


def is_view_intervention(name: str) -> bool:
    """Whether ``name`` is a valid view-intervention condition (never raises)."""
    try:
        return parse_condition(name).is_view_intervention
    except ValueError:
        return False


def format_strength(strength: float) -> str:
    """``6 -> "6"``, ``2.5 -> "2.5"``; the strength part of a ``blur_<view>_<s>`` name.

    Raises:
        ValueError: not a finite number >= 0.
    """
    if not is_real(strength, 0):
        raise ValueError(f"blur strength: expected a finite number >= 0, got {strength!r}")
    return str(int(strength)) if float(strength).is_integer() else str(strength)


def intervention_names(
    blur_strengths: Sequence[float] = DEFAULT_BLUR_STRENGTHS, *, gray: bool = False, swap: bool = False
) -> tuple[str, ...]:
    """The view-intervention names: both black-outs, (both gray-outs,) (both substitutions,) then graded blur of
    each view.

    Example:
        >>> intervention_names((0, 6))
        ('blackout_third', 'blackout_wrist', 'blur_third_0', 'blur_wrist_0', 'blur_third_6', 'blur_wrist_6')
    """
    names = [f"blackout_{v}" for v in VIEW_NAMES]
    if gray:
        names += [f"gray_{v}" for v in VIEW_NAMES]
    if swap:
        names += [f"swap_{v}" for v in VIEW_NAMES]
    for s in blur_strengths:
        txt = format_strength(s)
        names += [f"blur_{v}_{txt}" for v in VIEW_NAMES]
    return tuple(names)
