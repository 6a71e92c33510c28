"""Camera axis: the third-person camera orbits the point it looks at; the wrist camera never moves."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lightning_vrob._jsonio import to_json_value
from lightning_vrob.sim._mujoco import mat_to_quat_wxyz, name2id, quat_wxyz_to_mat, rot_about
from lightning_vrob.sim.shifts.base import Shift, model_set, register_shift, signed, unwrap

__all__ = ["CAMERA_TABLE", "CameraShift"]

#: Camera: max |azimuth| (deg), max |elevation change| (deg), max |relative distance change|, max |roll| (deg).
CAMERA_TABLE: dict[int, dict[str, float]] = {
    1: {"azimuth_deg": 5.0, "elevation_deg": 3.0, "distance_frac": 0.05, "roll_deg": 2.0},
    2: {"azimuth_deg": 10.0, "elevation_deg": 6.0, "distance_frac": 0.10, "roll_deg": 4.0},
    3: {"azimuth_deg": 15.0, "elevation_deg": 9.0, "distance_frac": 0.15, "roll_deg": 6.0},
    4: {"azimuth_deg": 22.0, "elevation_deg": 12.0, "distance_frac": 0.22, "roll_deg": 8.0},
    5: {"azimuth_deg": 30.0, "elevation_deg": 15.0, "distance_frac": 0.30, "roll_deg": 10.0},
}


@register_shift
class CameraShift(Shift):
    """Move the third-person camera about the point it looks at; the wrist camera never moves.

    The pivot is the point on the camera's optical axis closest to the centroid of the scene's objects (the
    table workspace). The camera is rotated about the world z axis through the pivot (azimuth), about the
    horizontal axis through the pivot (elevation, kept within 5..85 deg above the pivot), moved along the line of
    sight (distance) and rolled about its optical axis; the pivot stays at the image centre.

    Args:
        severity: see :class:`Shift`; table :data:`CAMERA_TABLE`.
        seed: see :class:`Shift`.
        camera: the camera to move.
    """

    name = "camera"

    def __init__(self, severity: int | None = None, seed: int = 0, camera: str = "agentview") -> None:
        super().__init__(severity, seed)
        if not isinstance(camera, str) or not camera:
            raise ValueError(f"`camera` must be a camera name, got {camera!r}")
        self.camera = camera

    def _stream_params(self) -> tuple[Any, ...]:
        return (self.camera,)

    def sample(self, rng: np.random.Generator, level: int) -> dict[str, float]:
        """Draw azimuth / elevation / roll (deg) and distance scale for ``level``."""
        row = CAMERA_TABLE[level]
        return {
            "azimuth_deg": signed(rng, row["azimuth_deg"]),
            "elevation_deg": signed(rng, row["elevation_deg"]),
            "distance_scale": 1.0 + signed(rng, row["distance_frac"]),
            "roll_deg": signed(rng, row["roll_deg"]),
        }

    @staticmethod
    def new_pose(
        pos: np.ndarray,
        rot: np.ndarray,
        pivot: np.ndarray,
        azimuth_deg: float,
        elevation_deg: float,
        distance_scale: float,
        roll_deg: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the camera after the move.

        Args:
            pos: camera position (3,) in the world.
            rot: camera orientation (3, 3) in the world (MuJoCo convention: looks along -z, y up).
            pivot: the point the camera orbits (3,).
            azimuth_deg: rotation about the world z axis through the pivot.
            elevation_deg: rotation raising the camera over the pivot (clamped to 5..85 deg of elevation).
            distance_scale: factor on the camera-pivot distance.
            roll_deg: rotation about the optical axis.

        Returns:
            ``(pos, rot)`` of the moved camera.
        """
        up = np.array([0.0, 0.0, 1.0])
        v = np.asarray(pos, dtype=np.float64) - pivot
        r_az = rot_about(up, math.radians(azimuth_deg))
        v = r_az @ v
        horiz = np.cross(up, v)
        cur_el = math.degrees(math.atan2(v[2], max(np.linalg.norm(v[:2]), 1e-9)))
        target_el = float(np.clip(cur_el + elevation_deg, 5.0, 85.0))
        r_el = np.eye(3) if np.linalg.norm(horiz) < 1e-9 else rot_about(horiz, -math.radians(target_el - cur_el))
        v = r_el @ v * float(distance_scale)
        new_rot = (
            r_el
            @ r_az
            @ np.asarray(rot, dtype=np.float64)
            @ rot_about(np.array([0.0, 0.0, 1.0]), math.radians(roll_deg))
        )
        return pivot + v, new_rot

    @staticmethod
    def pivot_of(pos: np.ndarray, rot: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The point on the optical axis of a camera at ``pos, rot`` closest to ``target``."""
        fwd = -np.asarray(rot)[:, 2]
        depth = max(float(np.dot(np.asarray(target) - pos, fwd)), 0.1)
        return np.asarray(pos) + depth * fwd

    def _apply(self, env: Any, rng: np.random.Generator) -> None:
        inner = unwrap(env)
        sim = inner.sim
        model, data = sim.model, sim.data
        cid = name2id(model, "mjOBJ_CAMERA", self.camera)
        if cid < 0:
            raise ValueError(f"`camera` {self.camera!r} is not in the scene")
        sim.forward()
        body = int(model.cam_bodyid[cid])
        b_pos, b_rot = np.array(data.xpos[body]), np.array(data.xmat[body]).reshape(3, 3)
        pos_w = b_pos + b_rot @ np.array(model.cam_pos[cid])
        rot_w = b_rot @ quat_wxyz_to_mat(model.cam_quat[cid])
        target = _objects_centroid(inner)
        if target is None:
            target = pos_w - rot_w[:, 2]
        pivot = self.pivot_of(pos_w, rot_w, target)
        params = self.sample(rng, self._level)
        new_pos_w, new_rot_w = self.new_pose(pos_w, rot_w, pivot, **params)
        model_set(model, "cam_pos", cid, b_rot.T @ (new_pos_w - b_pos))
        model_set(model, "cam_quat", cid, mat_to_quat_wxyz(b_rot.T @ new_rot_w))
        sim.forward()
        self._params = to_json_value({"camera": self.camera, **params, "pivot": pivot, "pos": new_pos_w}, ndigits=6)


def _objects_centroid(inner: Any) -> np.ndarray | None:
    """Mean world position of the scene's movable objects (root bodies), or None without objects."""
    objects = getattr(inner, "objects_dict", None) or {}
    model, data = inner.sim.model, inner.sim.data
    pts = []
    for obj in objects.values():
        bid = name2id(model, "mjOBJ_BODY", getattr(obj, "root_body", ""))
        if bid >= 0:
            pts.append(np.array(data.xpos[bid]))
    return np.mean(pts, axis=0) if pts else None
