"""MuJoCo geometry and model-state helpers shared by the env adapter, the expert and the shifts.

- rotations: robosuite's ``(x, y, z, w)`` observation quaternions and MuJoCo's ``(w, x, y, z)`` model quaternions
  (the latter converted by MuJoCo itself, so camera edits round-trip exactly), axis-angle, rotations about z and
  about an arbitrary axis;
- model lookups that accept robosuite's wrapped ``MjModel`` or the raw ``mujoco.MjModel``: names <-> ids, body
  subtrees, collision-geometry corner points of a subtree (:func:`body_shape`), contacts that penetrate;
- :class:`ModelSnapshot`, the one undo mechanism for runtime model edits: a copy of the editable part of a model,
  registered per model (:func:`model_snapshot`), restored by the env adapter between episodes and by a shift's
  ``undo`` on a raw LIBERO env (:func:`restore_snapshot`).

Quaternion <-> matrix conversions are hand-written (or MuJoCo's) rather than ``scipy.spatial.transform`` on
purpose: the expert's and the shifts' numbers are pinned bit for bit by recorded episodes, and these are the exact
formulas they were recorded with.
"""

from __future__ import annotations

import math
import weakref
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "ModelSnapshot",
    "Shape",
    "body_shape",
    "id2name",
    "mat_to_axis_angle",
    "mat_to_quat_wxyz",
    "model_snapshot",
    "name2id",
    "object_penetrations",
    "penetrating_pairs",
    "quat_wxyz_to_mat",
    "quat_xyzw_to_axis_angle",
    "quat_xyzw_to_mat",
    "restore_snapshot",
    "rot_about",
    "rot_z",
    "subtree_bodies",
    "wrap_angle",
]


def _mj() -> Any:
    from lightning_vrob._optional import require

    return require("mujoco", "sim", "MuJoCo simulation")


def _raw(model: Any) -> Any:
    """The raw ``mujoco.MjModel`` behind robosuite's wrapper (or the model itself)."""
    return getattr(model, "_model", model)


# ---------------------------------------------------------------------------------------------------- rotations
def quat_xyzw_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis * angle (3,), robosuite's convention (used by LIBERO's ``ee_states``)."""
    q = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(max(1.0 - w * w, 0.0))
    if den < 1e-9:
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


def quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) unit quaternion (robosuite observations) -> rotation matrix (3, 3)."""
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_wxyz_to_mat(quat: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion (MuJoCo model fields such as ``cam_quat``) -> rotation matrix, by MuJoCo."""
    mat = np.zeros(9)
    _mj().mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def mat_to_quat_wxyz(mat: np.ndarray) -> np.ndarray:
    """Rotation matrix -> (w, x, y, z) quaternion, by MuJoCo (the inverse of :func:`quat_wxyz_to_mat`)."""
    quat = np.zeros(4)
    _mj().mju_mat2Quat(quat, np.ascontiguousarray(mat, dtype=np.float64).reshape(9))
    return quat


def mat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> axis * angle (3,), stable near 0 and 180 degrees."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-7:
        return np.zeros(3)
    if math.pi - angle < 1e-4:  # near 180 degrees: axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        axis[1] = math.copysign(axis[1], r[0, 1] + r[1, 0]) if axis[0] > 1e-6 else axis[1]
        axis[2] = math.copysign(axis[2], r[0, 2] + r[2, 0]) if axis[0] > 1e-6 else axis[2]
        return axis / max(np.linalg.norm(axis), 1e-9) * angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    return axis * angle


def rot_z(theta: float) -> np.ndarray:
    """Rotation matrix about the world z axis by ``theta`` (rad)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` by ``angle`` (rad), Rodrigues."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def wrap_angle(a: float) -> float:
    """An angle wrapped into [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


# ---------------------------------------------------------------------------------------------------- model lookups
def name2id(model: Any, objtype: str, name: str) -> int:
    """``mj_name2id`` with the object type by name (``"mjOBJ_BODY"``); -1 when absent."""
    mujoco = _mj()
    return int(mujoco.mj_name2id(_raw(model), getattr(mujoco.mjtObj, objtype), name))


def id2name(model: Any, objtype: str, idx: int) -> str | None:
    """``mj_id2name`` with the object type by name; None for an unnamed object."""
    mujoco = _mj()
    return mujoco.mj_id2name(_raw(model), getattr(mujoco.mjtObj, objtype), int(idx))


def subtree_bodies(model: Any, root: int) -> set[int]:
    """``root`` and all its descendant bodies (MuJoCo orders bodies so that parents come first)."""
    out = {root}
    for b in range(root + 1, int(model.nbody)):
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return out


class OrientedBox(NamedTuple):
    """The horizontal bounding box of points along direction ``u = (cos phi, sin phi)`` and ``v`` across it."""

    phi: float
    u: np.ndarray  # (2,)
    v: np.ndarray  # (2,)
    width: float  # extent along u
    length: float  # extent along v
    center: np.ndarray  # (2,) xy


@dataclass
class Shape:
    """World-frame collision geometry of one body subtree: corner points and their bounds."""

    points: np.ndarray  # (K, 3)

    @property
    def lo(self) -> np.ndarray:
        return self.points.min(0)

    @property
    def hi(self) -> np.ndarray:
        return self.points.max(0)

    @property
    def center_xy(self) -> np.ndarray:
        return (self.lo[:2] + self.hi[:2]) / 2.0

    def oriented_boxes(self, step_deg: int) -> Iterator[OrientedBox]:
        """The horizontal bounding box of the points along each direction ``0, step_deg, ... < 180`` degrees."""
        xy = self.points[:, :2]
        for deg in range(0, 180, step_deg):
            phi = math.radians(deg)
            u = np.array([math.cos(phi), math.sin(phi)])
            v = np.array([-u[1], u[0]])
            pu, pv = xy @ u, xy @ v
            center = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
            yield OrientedBox(phi, u, v, float(pu.max() - pu.min()), float(pv.max() - pv.min()), center)

    def narrowest(self) -> tuple[float, float, np.ndarray]:
        """(width along the narrowest horizontal direction, its angle, centre xy of that oriented box)."""
        best = (math.inf, 0.0, self.center_xy)
        for box in self.oriented_boxes(3):
            if box.width < best[0] - 1e-6:
                best = (box.width, box.phi, box.center)
        return best


_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def body_shape(sim: Any, body_name: str) -> Shape:
    """The corners of the collision geoms' bounding boxes of a body's subtree, in the world frame.

    Raises:
        KeyError: no body of that name.
    """
    model, data = sim.model._model, sim.data._data
    root = name2id(model, "mjOBJ_BODY", body_name)
    if root < 0:
        raise KeyError(f"body {body_name!r} not in the model")
    bodies = subtree_bodies(model, root)
    pts = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) not in bodies:
            continue
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        aabb = model.geom_aabb[g]
        local = aabb[:3] + _BOX_SIGNS * aabb[3:]
        pts.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    if not pts:  # no collision geoms: fall back to the body position
        pts.append(data.xpos[root][None, :])
    return Shape(np.concatenate(pts, axis=0))


def penetrating_pairs(sim: Any, bodies: set[int], tol: float = 1e-3) -> set[tuple[int, int]]:
    """(body in ``bodies``, body outside) pairs in contact deeper than ``tol`` (m)."""
    model, data = sim.model, sim.data
    pairs = set()
    for k in range(int(data.ncon)):
        con = data.contact[k]
        if con.dist > -tol:
            continue
        b1, b2 = int(model.geom_bodyid[con.geom1]), int(model.geom_bodyid[con.geom2])
        if (b1 in bodies) != (b2 in bodies):
            pairs.add((b1, b2) if b1 in bodies else (b2, b1))
    return pairs


def object_penetrations(sim: Any, body: int, tol: float = 2e-3) -> set[int]:
    """Bodies outside ``body``'s subtree that it penetrates deeper than ``tol`` (m)."""
    return {other for _, other in penetrating_pairs(sim, subtree_bodies(sim.model, body), tol)}


# ---------------------------------------------------------------------------------------------------- model undo
class ModelSnapshot:
    """The editable part of an MjModel, to undo runtime edits (env shifts) between episodes.

    Every array under 1 MB (cameras, lights, materials, geom colours, body poses, ...: ~0.6 MB on LIBERO
    scenes, restored in ~2 ms), the headlight, the render-scene flags, and a CRC of the texture pixels
    (``tex_data``, 143 MB: a change there cannot be undone cheaply, so :meth:`restore` reports it and the caller
    rebuilds the env instead).

    Args:
        model: the raw ``mujoco.MjModel`` (or robosuite's wrapper).
        render_context: robosuite's offscreen render context, whose scene flags are saved too (or None).
    """

    _SMALL = 1 << 20

    def __init__(self, model: Any, render_context: Any | None = None) -> None:
        model = _raw(model)
        self._arrays: dict[str, np.ndarray] = {}
        for name in dir(model):
            if name.startswith("_") or name == "tex_data":
                continue
            try:
                value = getattr(model, name)
            except Exception:  # noqa: BLE001 - some attributes are not readable; they are not state
                continue
            if isinstance(value, np.ndarray) and value.nbytes < self._SMALL:
                self._arrays[name] = value.copy()
        hl = model.vis.headlight
        self._headlight = (hl.ambient.copy(), hl.diffuse.copy(), hl.specular.copy(), int(hl.active))
        self._tex_crc = self._crc(model)
        self._flags = None if render_context is None else np.array(render_context.scn.flags).copy()

    @staticmethod
    def _crc(model: Any) -> int:
        data = getattr(model, "tex_data", None)
        return 0 if data is None or data.size == 0 else zlib.crc32(memoryview(np.ascontiguousarray(data)))

    def restore(self, model: Any, render_context: Any | None = None, *, check_textures: bool = True) -> int:
        """Write the snapshot back.

        Args:
            model: the model the snapshot was taken of.
            render_context: its render context (scene flags restored when the snapshot saved them).
            check_textures: compare the texture pixels' CRC (~0.1 s on LIBERO scenes).

        Returns:
            The number of arrays that had changed and were restored, or -1 when the texture pixels changed (the
            env must be rebuilt; everything else was restored).
        """
        model = _raw(model)
        restored = 0
        for name, saved in self._arrays.items():
            live = getattr(model, name)
            if live.shape == saved.shape and not np.array_equal(live, saved):
                live[...] = saved
                restored += 1
        hl = model.vis.headlight
        hl.ambient[:], hl.diffuse[:], hl.specular[:] = self._headlight[0], self._headlight[1], self._headlight[2]
        hl.active = self._headlight[3]
        if render_context is not None and self._flags is not None:
            render_context.scn.flags[:] = self._flags
        if check_textures and self._crc(model) != self._tex_crc:
            return -1
        return restored


# One pristine snapshot per live model (weakly keyed: a model rebuilt by a hard reset starts clean and the old
# snapshot goes with the old model). The env adapter registers its own when it builds an env; a shift editing a
# raw LIBERO env registers one before its first edit.
_SNAPSHOTS: weakref.WeakKeyDictionary[Any, ModelSnapshot] = weakref.WeakKeyDictionary()


def model_snapshot(model: Any, render_context: Any | None = None) -> ModelSnapshot:
    """The pristine snapshot of ``model``, taken now if none is registered (call before editing the model)."""
    raw = _raw(model)
    snap = _SNAPSHOTS.get(raw)
    if snap is None:
        snap = _SNAPSHOTS[raw] = ModelSnapshot(raw, render_context)
    return snap


def restore_snapshot(model: Any, *, check_textures: bool = False) -> int:
    """Undo every edit of ``model`` since its snapshot was taken (0 when it has none or nothing changed).

    Returns:
        The number of arrays restored (-1 when ``check_textures`` and the texture pixels changed).
    """
    snap = _SNAPSHOTS.get(_raw(model))
    return 0 if snap is None else snap.restore(model, check_textures=check_textures)
