"""Environment shifts: the seven LIBERO-Plus perturbation axes applied at runtime to a LIBERO env.

A :class:`Shift` perturbs one episode along one axis, at one of five severity levels, deterministically given
its seed (see :mod:`lightning_vrob.sim.shifts.base` for the hooks the env adapter calls). One module per axis,
each with its severity table:

========== ============================================================================================
camera     agentview pose about the pivot it looks at (azimuth, elevation, distance, roll); wrist untouched
robot      arm joint offsets after ``set_init_state``; the OSC goal and nullspace posture follow them
language   paraphrase templates: verbs, sentence structure, framing, context (never digits or parameters)
light      diffuse / ambient / specular intensity and colour, light direction, shadows
background floor / wall / table material tint (``mat_rgba``) and texture swaps (``mat_texid``)
noise      gaussian noise, motion blur, zoom blur, fog, glass blur on the third-person image only
layout     object xy / yaw jitter with collision-checked placement and settling steps
========== ============================================================================================

Each class registers its axis with ``@register_shift``; :func:`make_shift` builds one by condition name. The
condition names are owned by :mod:`lightning_vrob.conditions` (``SHIFT_AXES``). The official LIBERO-Plus task
files are read by :mod:`lightning_vrob.sim.liberoplus` and BDDL fields by :mod:`lightning_vrob.sim.bddl`.

Example:
    >>> shift = make_shift("language", severity=2, seed=0)
    >>> shift.transform_instruction("put the bowl on the plate") != "put the bowl on the plate"
    True
"""

from lightning_vrob.sim.shifts.background import BACKGROUND_MATERIALS, BACKGROUND_TABLE, BackgroundShift
from lightning_vrob.sim.shifts.base import (
    SEVERITY_LEVELS,
    THIRD_IMAGE_KEY,
    WRIST_IMAGE_KEY,
    Shift,
    make_shift,
    refresh_observation,
    register_shift,
    registered_shifts,
    restore_model,
)
from lightning_vrob.sim.shifts.camera import CAMERA_TABLE, CameraShift
from lightning_vrob.sim.shifts.language import LANGUAGE_TABLE, LanguageShift, paraphrase, strip_leaked_parameters
from lightning_vrob.sim.shifts.layout import LAYOUT_TABLE, LayoutShift
from lightning_vrob.sim.shifts.light import LIGHT_TABLE, LightShift
from lightning_vrob.sim.shifts.noise import NOISE_KINDS, NoiseShift, apply_sensor_noise
from lightning_vrob.sim.shifts.robot import ROBOT_TABLE, RobotInitShift

__all__ = [
    "BACKGROUND_MATERIALS",
    "BACKGROUND_TABLE",
    "CAMERA_TABLE",
    "LANGUAGE_TABLE",
    "LAYOUT_TABLE",
    "LIGHT_TABLE",
    "NOISE_KINDS",
    "ROBOT_TABLE",
    "SEVERITY_LEVELS",
    "THIRD_IMAGE_KEY",
    "WRIST_IMAGE_KEY",
    "BackgroundShift",
    "CameraShift",
    "LanguageShift",
    "LayoutShift",
    "LightShift",
    "NoiseShift",
    "RobotInitShift",
    "Shift",
    "apply_sensor_noise",
    "make_shift",
    "paraphrase",
    "refresh_observation",
    "register_shift",
    "registered_shifts",
    "restore_model",
    "strip_leaked_parameters",
]
