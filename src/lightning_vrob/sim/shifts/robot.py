"""Robot axis: the arm starts from offset joint angles (the controller holds the new pose)."""

from __future__ import annotations

from typing import Any

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob._jsonio import to_json_value
from lightning_vrob.sim._mujoco import id2name, name2id, penetrating_pairs
from lightning_vrob.sim.shifts.base import Shift, register_shift, reset_controller, signed, unwrap

__all__ = ["ROBOT_TABLE", "RobotInitShift"]

#: Robot initial state: max |offset| per arm joint (rad), clipped to the joint range.
ROBOT_TABLE: dict[int, dict[str, float]] = {
    1: {"joint_offset_rad": 0.05},
    2: {"joint_offset_rad": 0.10},
    3: {"joint_offset_rad": 0.15},
    4: {"joint_offset_rad": 0.20},
    5: {"joint_offset_rad": 0.25},
}


@register_shift
class RobotInitShift(Shift):
    """Offset the arm joints after ``set_init_state``, so the episode starts from another configuration.

    The offsets are clipped to the joint range, resampled (up to ``max_tries`` times, shrinking by 0.8 after every
    failure) when the arm would penetrate the table or an object, and followed by zero joint velocities,
    ``sim.forward()`` and a reset of the controller (OSC goal pose and nullspace posture), so a zero action holds
    the new pose instead of pulling the arm back.

    Args:
        severity: see :class:`Shift`; table :data:`ROBOT_TABLE`.
        seed: see :class:`Shift`.
        max_tries: placement attempts before giving up (then no offset is applied and ``describe()`` says so).
    """

    name = "robot"

    def __init__(self, severity: int | None = None, seed: int = 0, max_tries: int = 10) -> None:
        super().__init__(severity, seed)
        if not is_int(max_tries, 1):
            raise ValueError(f"`max_tries` must be a positive int, got {max_tries!r}")
        self.max_tries = max_tries

    def _apply(self, env: Any, rng: np.random.Generator) -> None:
        inner = unwrap(env)
        sim = inner.sim
        robot = inner.robots[0]
        qidx = np.asarray(robot._ref_joint_pos_indexes)
        vidx = np.asarray(robot._ref_joint_vel_indexes)
        jids = [name2id(sim.model, "mjOBJ_JOINT", j) for j in robot.robot_joints]
        lo = np.array([sim.model.jnt_range[j][0] if sim.model.jnt_limited[j] else -np.inf for j in jids])
        hi = np.array([sim.model.jnt_range[j][1] if sim.model.jnt_limited[j] else np.inf for j in jids])
        q0 = np.array(sim.data.qpos[qidx])
        max_abs = ROBOT_TABLE[self._level]["joint_offset_rad"]
        offsets = np.array([signed(rng, max_abs) for _ in qidx])
        robot_bodies = _robot_body_ids(inner)
        base_contacts = penetrating_pairs(sim, robot_bodies)
        applied, tries = np.zeros_like(q0), 0
        while tries < self.max_tries:
            tries += 1
            q = np.clip(q0 + offsets, lo + 0.01, hi - 0.01)
            sim.data.qpos[qidx] = q
            sim.forward()
            if penetrating_pairs(sim, robot_bodies) <= base_contacts:
                applied = q - q0
                break
            offsets = offsets * 0.8
        else:
            sim.data.qpos[qidx] = q0
        sim.data.qvel[vidx] = 0.0
        sim.data.qacc_warmstart[:] = 0.0
        sim.forward()
        reset_controller(robot)
        self._params = to_json_value(
            {
                "joint_offsets": applied,
                "tries": tries,
                "placed": bool(np.any(applied != 0)),
                "qpos": sim.data.qpos[qidx],
            },
            ndigits=6,
        )


def _robot_body_ids(inner: Any) -> set[int]:
    model = inner.sim.model
    prefixes = ("robot", "gripper", "mount")
    return {i for i in range(model.nbody) if (id2name(model, "mjOBJ_BODY", i) or "").startswith(prefixes)}
