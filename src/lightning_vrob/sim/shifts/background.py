"""Background axis: floor / wall / table material tints and texture swaps."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from lightning_vrob._jsonio import to_json_value
from lightning_vrob.sim._mujoco import id2name, name2id
from lightning_vrob.sim.shifts.base import Shift, model_set, register_shift, unwrap

__all__ = ["BACKGROUND_MATERIALS", "BACKGROUND_TABLE", "BackgroundShift"]

BACKGROUND_MATERIALS: tuple[str, ...] = ("floorplane", "walls_mat", "table_texture", "table_legs", "table_mat")

#: Background: tint strength (rgb = (1 - a) * 1 + a * random colour) and per-material texture-swap probability.
BACKGROUND_TABLE: dict[int, dict[str, float]] = {
    1: {"tint_strength": 0.20, "swap_prob": 0.0},
    2: {"tint_strength": 0.35, "swap_prob": 0.25},
    3: {"tint_strength": 0.50, "swap_prob": 0.5},
    4: {"tint_strength": 0.65, "swap_prob": 0.75},
    5: {"tint_strength": 0.80, "swap_prob": 1.0},
}


@register_shift
class BackgroundShift(Shift):
    """Tint the floor / wall / table materials and swap their textures for other textures of the scene.

    Only the scene's own textures are used for swaps (no object, robot or gripper texture), and only between
    textures of the same type (2-D with 2-D, cube with cube). Materials missing from a scene are skipped.

    Args:
        severity: see :class:`Shift`; table :data:`BACKGROUND_TABLE`.
        seed: see :class:`Shift`.
        materials: material names to perturb.
    """

    name = "background"

    def __init__(
        self, severity: int | None = None, seed: int = 0, materials: Sequence[str] = BACKGROUND_MATERIALS
    ) -> None:
        super().__init__(severity, seed)
        if isinstance(materials, str) or not materials or not all(isinstance(m, str) for m in materials):
            raise ValueError(f"`materials` must be a non-empty sequence of material names, got {materials!r}")
        self.materials = tuple(materials)

    def _stream_params(self) -> tuple[Any, ...]:
        return self.materials

    @staticmethod
    def scene_textures(inner: Any) -> list[int]:
        """Texture ids that belong to the scene (not to objects, fixtures-as-objects, the robot or gripper)."""
        model = inner.sim.model
        prefixes = tuple(f"{n}_" for n in (*(getattr(inner, "objects_dict", None) or {}),)) + (
            "robot",
            "gripper",
            "mount",
        )
        out = []
        for t in range(int(model.ntex)):
            name = id2name(model, "mjOBJ_TEXTURE", t)
            if name and not name.startswith(prefixes):
                out.append(t)
        return out

    def _apply(self, env: Any, rng: np.random.Generator) -> None:
        inner = unwrap(env)
        sim = inner.sim
        model = sim.model
        row = BACKGROUND_TABLE[self._level]
        textures = self.scene_textures(inner)
        role = 1  # mjTEXROLE_RGB
        applied: dict[str, Any] = {}
        for mat_name in self.materials:
            mid = name2id(model, "mjOBJ_MATERIAL", mat_name)
            if mid < 0:
                continue
            color = rng.uniform(0.15, 1.0, size=3)
            alpha = row["tint_strength"] * rng.uniform(0.75, 1.0)
            rgba = np.array(model.mat_rgba[mid], dtype=np.float64)
            rgba[:3] = rgba[:3] * ((1.0 - alpha) + alpha * color)
            model_set(model, "mat_rgba", mid, rgba)
            entry: dict[str, Any] = {"rgba": rgba}
            texid = np.array(model.mat_texid[mid])
            cur = int(texid[role]) if texid.ndim else int(texid)
            if cur >= 0 and rng.uniform() < row["swap_prob"]:
                same_type = [t for t in textures if t != cur and model.tex_type[t] == model.tex_type[cur]]
                if same_type:
                    new = int(rng.choice(same_type))
                    if texid.ndim:
                        texid[role] = new
                    else:
                        texid = np.array(new)
                    model_set(model, "mat_texid", mid, texid)
                    entry["texture"] = id2name(model, "mjOBJ_TEXTURE", new)
            applied[mat_name] = entry
        sim.forward()
        self._params = to_json_value({"materials": applied}, ndigits=6)
