"""Layout axis: object xy / yaw jitter with collision-checked placement and settling steps."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob._jsonio import to_json_value
from lightning_vrob.sim._mujoco import name2id, object_penetrations
from lightning_vrob.sim.shifts.base import Shift, mujoco, register_shift, reset_controller, signed, unwrap

__all__ = ["LAYOUT_TABLE", "LayoutShift"]

#: Object layout: max |xy jitter| per axis (m; 3 cm x severity / 3) and max |yaw change| (deg).
LAYOUT_TABLE: dict[int, dict[str, float]] = {
    1: {"xy_m": 0.01, "yaw_deg": 15.0},
    2: {"xy_m": 0.02, "yaw_deg": 30.0},
    3: {"xy_m": 0.03, "yaw_deg": 60.0},
    4: {"xy_m": 0.04, "yaw_deg": 120.0},
    5: {"xy_m": 0.05, "yaw_deg": 180.0},
}


@register_shift
class LayoutShift(Shift):
    """Jitter each movable object's xy position and yaw, then let the scene settle.

    Each object (free joint) is moved by up to ``xy_m`` per axis and turned by up to ``yaw_deg``; a move that
    makes the object penetrate another body is resampled (``max_tries``, then the object stays put). Then the
    physics runs ``settle_steps`` control periods with the robot held still, so objects come to rest. No distractor
    objects are added: a compiled MuJoCo model cannot gain bodies at runtime; LIBERO-Plus ``_add_`` tasks carry
    distractors where their assets are installed (see :func:`~lightning_vrob.sim.liberoplus.liberoplus_tasks`).

    Args:
        severity: see :class:`Shift`; table :data:`LAYOUT_TABLE`.
        seed: see :class:`Shift`.
        settle_steps: control periods of settling (the env's ``control_timestep`` each).
        max_tries: placement attempts per object.
    """

    name = "layout"

    def __init__(self, severity: int | None = None, seed: int = 0, settle_steps: int = 20, max_tries: int = 10) -> None:
        super().__init__(severity, seed)
        for arg, val in (("settle_steps", settle_steps), ("max_tries", max_tries)):
            if not is_int(val, 0 if arg == "settle_steps" else 1):
                raise ValueError(
                    f"`{arg}` must be a {'non-negative' if arg == 'settle_steps' else 'positive'} int, got {val!r}"
                )
        self.settle_steps = settle_steps
        self.max_tries = max_tries

    def _apply(self, env: Any, rng: np.random.Generator) -> None:
        inner = unwrap(env)
        sim = inner.sim
        model, data = sim.model, sim.data
        row = LAYOUT_TABLE[self._level]
        moved: dict[str, Any] = {}
        for name, obj in (getattr(inner, "objects_dict", None) or {}).items():
            joints = [j for j in getattr(obj, "joints", []) if name2id(model, "mjOBJ_JOINT", j) >= 0]
            free = [j for j in joints if model.jnt_type[name2id(model, "mjOBJ_JOINT", j)] == 0]  # mjJNT_FREE
            if not free:
                continue
            jname = free[0]
            q0 = np.array(sim.data.get_joint_qpos(jname))
            body = name2id(model, "mjOBJ_BODY", obj.root_body)
            before = object_penetrations(sim, body)
            placed = None
            for _ in range(self.max_tries):
                dx, dy = signed(rng, row["xy_m"]), signed(rng, row["xy_m"])
                yaw = math.radians(signed(rng, row["yaw_deg"]))
                q = q0.copy()
                q[0] += dx
                q[1] += dy
                qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
                quat = np.zeros(4)
                mujoco().mju_mulQuat(quat, qz, q0[3:7])
                q[3:7] = quat
                sim.data.set_joint_qpos(jname, q)
                sim.forward()
                if object_penetrations(sim, body) <= before:
                    placed = {"dx": dx, "dy": dy, "yaw_deg": math.degrees(yaw)}
                    break
            if placed is None:
                sim.data.set_joint_qpos(jname, q0)
                sim.forward()
            moved[name] = placed
        self._settle(inner)
        for name, obj in (getattr(inner, "objects_dict", None) or {}).items():
            bid = name2id(model, "mjOBJ_BODY", obj.root_body)
            if name in moved and bid >= 0 and moved[name] is not None:
                moved[name]["xy_after_settle"] = np.array(data.xpos[bid][:2])
        self._params = to_json_value(
            {"objects": moved, "settle_steps": self.settle_steps, "distractors_added": 0}, ndigits=6
        )

    def _settle(self, inner: Any) -> None:
        """Run the physics for ``settle_steps`` control periods holding the robot still."""
        sim = inner.sim
        robot = inner.robots[0]
        qidx = list(robot._ref_joint_pos_indexes) + list(robot._ref_gripper_joint_pos_indexes or [])
        vidx = list(robot._ref_joint_vel_indexes) + list(robot._ref_gripper_joint_vel_indexes or [])
        hold = np.array(sim.data.qpos[qidx])
        sim.data.qacc_warmstart[:] = 0.0  # the solver's warm start would carry the previous episode into this one
        substeps = int(round(inner.control_timestep / inner.model_timestep))
        ctrl = np.array(sim.data.ctrl)
        for _ in range(self.settle_steps * substeps):
            sim.data.ctrl[:] = ctrl
            sim.step()
            sim.data.qpos[qidx] = hold
            sim.data.qvel[vidx] = 0.0
        sim.forward()
        reset_controller(robot)
