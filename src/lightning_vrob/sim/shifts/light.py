"""Light axis: diffuse / ambient / specular intensity and colour, light direction, shadows."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lightning_vrob._jsonio import to_json_value
from lightning_vrob.sim._mujoco import rot_about
from lightning_vrob.sim.shifts.base import Shift, model_set, register_shift, signed, unwrap

__all__ = ["LIGHT_TABLE", "LightShift"]

#: Lighting: max |relative diffuse change| (brighter or darker), max per-channel colour tint, ambient added (max),
#: max |specular change|, max tilt of each light's direction (deg), probability that lights cast shadows.
LIGHT_TABLE: dict[int, dict[str, float]] = {
    1: {"diffuse_frac": 0.20, "tint": 0.05, "ambient": 0.05, "specular": 0.10, "tilt_deg": 10.0, "shadow_prob": 0.2},
    2: {"diffuse_frac": 0.35, "tint": 0.10, "ambient": 0.10, "specular": 0.15, "tilt_deg": 20.0, "shadow_prob": 0.4},
    3: {"diffuse_frac": 0.50, "tint": 0.15, "ambient": 0.15, "specular": 0.20, "tilt_deg": 30.0, "shadow_prob": 0.6},
    4: {"diffuse_frac": 0.60, "tint": 0.20, "ambient": 0.20, "specular": 0.25, "tilt_deg": 40.0, "shadow_prob": 0.8},
    5: {"diffuse_frac": 0.70, "tint": 0.25, "ambient": 0.25, "specular": 0.30, "tilt_deg": 50.0, "shadow_prob": 1.0},
}


@register_shift
class LightShift(Shift):
    """Change the scene lights: diffuse intensity and colour, ambient, specular, direction and shadows.

    Args:
        severity: see :class:`Shift`; table :data:`LIGHT_TABLE`.
        seed: see :class:`Shift`.
    """

    name = "light"

    def _apply(self, env: Any, rng: np.random.Generator) -> None:
        inner = unwrap(env)
        sim = inner.sim
        model = sim.model
        row = LIGHT_TABLE[self._level]
        gain = 1.0 + signed(rng, row["diffuse_frac"])
        tint = 1.0 + rng.uniform(-row["tint"], row["tint"], size=3)
        ambient = rng.uniform(0.5, 1.0) * row["ambient"]
        specular = signed(rng, row["specular"])
        shadows = bool(rng.uniform() < row["shadow_prob"])
        lights = []
        for i in range(int(model.nlight)):
            diffuse = np.clip(np.array(model.light_diffuse[i]) * gain * tint, 0.0, 1.5)
            amb = np.clip(np.array(model.light_ambient[i]) + ambient * tint, 0.0, 1.0)
            spec = np.clip(np.array(model.light_specular[i]) + specular, 0.0, 1.0)
            d = np.array(model.light_dir[i], dtype=np.float64)
            d = d / max(np.linalg.norm(d), 1e-9)
            tilt, turn = math.radians(rng.uniform(0.5, 1.0) * row["tilt_deg"]), rng.uniform(0, 2 * math.pi)
            perp = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
            perp = rot_about(d, turn) @ (perp / np.linalg.norm(perp))
            new_d = rot_about(perp, tilt) @ d
            if new_d[2] > -0.2:  # keep the light pointing down onto the scene
                new_d[2] = -0.2
                new_d = new_d / np.linalg.norm(new_d)
            model_set(model, "light_diffuse", i, diffuse)
            model_set(model, "light_ambient", i, amb)
            model_set(model, "light_specular", i, spec)
            model_set(model, "light_dir", i, new_d)
            model_set(model, "light_castshadow", i, shadows)
            lights.append({"diffuse": diffuse, "ambient": amb, "specular": spec, "dir": new_d})
        sim.forward()
        self._params = to_json_value(
            {
                "diffuse_gain": gain,
                "tint": tint,
                "ambient_added": ambient,
                "specular_delta": specular,
                "shadows": shadows,
                "lights": lights,
            },
            ndigits=6,
        )
