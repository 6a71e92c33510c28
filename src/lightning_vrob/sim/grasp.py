"""The expert's view of a LIBERO scene: goal terms, object geometry, placement targets and grasp planning.

Everything here reads privileged simulator state (object poses, collision geometry, BDDL regions) through
:class:`Scene`; the waypoint controller that uses it is :class:`lightning_vrob.sim.expert.WaypointExpert`.

Objects narrower than the gripper (cans, boxes, bottles) are grasped at their centre, across their narrowest
horizontal extent; wider ones (bowls, plates) at the rim nearest the robot, fingers across the wall. Goals that
need articulation (drawers, knobs, closed cabinets or microwaves) raise :class:`UnsupportedTaskError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lightning_vrob.sim._mujoco import Shape, body_shape, name2id, wrap_angle
from lightning_vrob.sim.envs import SimEnv

__all__ = ["MAX_GRIPPER_WIDTH", "Grasp", "PickPlace", "Scene", "UnsupportedTaskError", "grasp_yaw", "plan_pick_place"]

MAX_GRIPPER_WIDTH = 0.072
"""Objects wider than this (m) are grasped at the rim."""


class UnsupportedTaskError(ValueError):
    """The task's goal needs a skill the scripted expert does not have (articulation, pushing, ...)."""


@dataclass(frozen=True)
class PickPlace:
    """One goal term: put ``obj`` in/on ``target``.

    Attributes:
        obj: object name (a key of the env's ``objects_dict``).
        target: object name or site (region) name.
        relation: ``"in"`` or ``"on"``.
    """

    obj: str
    target: str
    relation: str


@dataclass
class Grasp:
    """A planned grasp: end-effector point, yaw, the height to approach from and the fingers' closing angle."""

    point: np.ndarray  # world xyz for the end effector
    yaw: float
    approach_z: float
    close_dir: float


def grasp_yaw(close_dir: float) -> float:
    """End-effector yaw in (-pi/2, pi/2] whose y axis (the fingers' closing axis) is along ``close_dir``."""
    yaw = wrap_angle(close_dir + math.pi / 2)
    if yaw > math.pi / 2:
        yaw -= math.pi
    elif yaw <= -math.pi / 2:
        yaw += math.pi
    return yaw


_ARTICULATED_HINTS = ("cabinet_1_top_region", "cabinet_1_middle_region", "cabinet_1_bottom_region", "microwave")


def plan_pick_place(env: SimEnv) -> list[PickPlace]:
    """The goal terms of a LIBERO task as pick-and-place steps.

    Raises:
        UnsupportedTaskError: a goal term is not ``in``/``on``, or its target is inside an articulated fixture.
    """
    inner = env.raw_env
    goal = getattr(inner, "parsed_problem", {}).get("goal_state")
    if not goal:
        raise UnsupportedTaskError(f"{env.info.name}: no BDDL goal to plan from")
    steps = []
    for term in goal:
        pred = str(term[0]).lower()
        if pred not in ("in", "on") or len(term) != 3:
            raise UnsupportedTaskError(f"{env.info.name}: goal term {term} needs a skill the expert lacks")
        obj, target = str(term[1]), str(term[2])
        if obj not in inner.objects_dict:
            raise UnsupportedTaskError(f"{env.info.name}: goal object {obj!r} is a fixture, it cannot be picked")
        if any(h in target for h in _ARTICULATED_HINTS):
            raise UnsupportedTaskError(f"{env.info.name}: target {target!r} is inside an articulated fixture")
        shape = body_shape(env.sim, inner.objects_dict[obj].root_body)
        if shape.narrowest()[0] > MAX_GRIPPER_WIDTH and shape.hi[2] - shape.lo[2] < 0.03:
            raise UnsupportedTaskError(f"{env.info.name}: {obj!r} is too wide to grasp and too flat for a rim grasp")
        steps.append(PickPlace(obj, target, pred))
    return steps


class Scene:
    """Privileged queries of one env's scene (object poses and shapes, targets, free spots, grasps).

    Args:
        env: the adapter (``env.sim`` and ``env.raw_env`` are read, never written).
    """

    def __init__(self, env: SimEnv) -> None:
        self.env = env

    def obj_body(self, name: str) -> str:
        inner = self.env.raw_env
        obj = inner.objects_dict.get(name) or inner.fixtures_dict.get(name)
        return obj.root_body

    def shape(self, name: str) -> Shape:
        return body_shape(self.env.sim, self.obj_body(name))

    def obj_pos(self, name: str) -> np.ndarray:
        inner = self.env.raw_env
        return np.array(inner.sim.data.body_xpos[inner.obj_body_id[name]])

    def robot_base_xy(self) -> np.ndarray:
        bid = name2id(self.env.sim.model, "mjOBJ_BODY", "robot0_base")
        return np.array(self.env.sim.data._data.xpos[max(bid, 0)][:2])

    def target_geometry(self, step: PickPlace) -> tuple[np.ndarray, float]:
        """(target xy for the object's centre, the height the object's bottom must clear)."""
        inner = self.env.raw_env
        if step.target in inner.objects_dict or step.target in inner.fixtures_dict:
            shape = self.shape(step.target)
            return self.obj_pos(step.target)[:2].copy(), float(shape.hi[2])
        sites = getattr(inner, "object_sites_dict", {})
        if step.target not in sites:
            raise UnsupportedTaskError(f"{self.env.info.name}: unknown target {step.target!r}")
        data, model = inner.sim.data, inner.sim.model
        sid = model.site_name2id(step.target)
        pos = np.array(data.site_xpos[sid])
        site = sites[step.target]
        parent = getattr(site, "parent_name", None)
        if parent and (parent in inner.objects_dict or parent in inner.fixtures_dict):
            top = float(self.shape(parent).hi[2])
            if step.relation == "on":
                # regions on top of a fixture (cabinet top, stove burner): rest on the fixture's top near the site
                top = max(float(pos[2]), top if "top" in step.target or "cook" in step.target else float(pos[2]))
        else:
            top = float(pos[2])
        xy = pos[:2]
        if step.relation == "in":  # a container: drop beside what is already inside, not on top of it
            xy = self.free_spot(step.obj, xy, np.asarray(model.site_size[sid][:2]), data.site_xmat[sid].reshape(3, 3))
        return xy, top

    def free_spot(self, obj: str, center: np.ndarray, half: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """The point of a 3x3 grid over the inner half of a region farthest from other objects inside it."""
        inner = self.env.raw_env
        others = []
        for name in inner.objects_dict:
            if name == obj:
                continue
            p = self.obj_pos(name)[:2]
            if np.linalg.norm(p - center) < float(np.linalg.norm(half)) + 0.02:
                others.append(p)
        if not others:
            return center
        best, best_d = center, -1.0
        for u in (-0.5, 0.0, 0.5):
            for v in (-0.5, 0.0, 0.5):
                cand = center + rot[:2, :2] @ (np.array([u, v]) * half)
                d = min(float(np.linalg.norm(cand - o)) for o in others) - 0.01 * (abs(u) + abs(v))
                if d > best_d:
                    best, best_d = cand, d
        return best

    def scene_top(self, exclude: str) -> float:
        inner = self.env.raw_env
        top = 0.0
        for name in list(inner.objects_dict) + list(inner.fixtures_dict):
            if name == exclude:
                continue
            try:
                hi = self.shape(name).hi[2]
            except KeyError:
                continue
            if hi < 1.5:  # skip walls / tall room fixtures far above the workspace
                top = max(top, float(hi))
        return top

    def neighbour_points(self, name: str) -> np.ndarray:
        inner = self.env.raw_env
        pts = []
        for other in list(inner.objects_dict) + list(inner.fixtures_dict):
            if other == name:
                continue
            try:
                pts.append(self.shape(other).points)
            except KeyError:
                continue
        return np.concatenate(pts, axis=0) if pts else np.zeros((0, 3))

    @staticmethod
    def clearance(points: np.ndarray, center: np.ndarray, close_dir: float, grasp_z: float) -> float:
        """Signed clearance between neighbours' points and the fingers' and hand's footprints (m)."""
        if len(points) == 0:
            return 1.0
        u = np.array([math.cos(close_dir), math.sin(close_dir)])
        v = np.array([-u[1], u[0]])
        d = points[:, :2] - center
        du, dv = np.abs(d @ u), np.abs(d @ v)
        best = 1.0
        for hu, hv, z_min in ((0.055, 0.015, grasp_z - 0.015), (0.11, 0.035, grasp_z + 0.045)):
            sel = points[:, 2] > z_min
            if sel.any():
                best = min(best, float(np.min(np.maximum(du[sel] - hu, dv[sel] - hv))))
        return best

    def plan_grasp(self, name: str, avoid: tuple[float, ...] = ()) -> Grasp:
        """Grasp point and yaw: the feasible closing direction with the most room around the hand."""
        shape = self.shape(name)
        lo, hi = shape.lo, shape.hi
        height = float(hi[2] - lo[2])
        neighbours = self.neighbour_points(name)
        width, _, _ = shape.narrowest()
        candidates: list[tuple[float, float, np.ndarray, float]] = []  # (score, close_dir, point_xy, z)
        if width <= MAX_GRIPPER_WIDTH:
            z = max(float(hi[2]) - min(0.03, 0.45 * height), float(lo[2]) + 0.008)
            for box in shape.oriented_boxes(10):
                if box.width > MAX_GRIPPER_WIDTH:
                    continue
                reach = max(0.0, box.length / 2 - 0.02)  # slide along long objects, off a neighbour
                for shift in sorted({0.0, -min(reach, 0.015), min(reach, 0.015), -reach, reach}):
                    point = box.center + box.v * shift
                    score = (
                        min(self.clearance(neighbours, point, box.phi, z), 0.03)
                        - 0.2 * max(box.width - width, 0.0)
                        - 0.05 * abs(shift)
                    )
                    candidates.append((score, box.phi, point, z))
        else:  # rim grasp, fingers across the wall, on the side with room and the least wrist rotation
            c = shape.center_xy
            rel = shape.points[:, :2] - c
            base = self.robot_base_xy()
            for k in range(12):
                ang = k * math.radians(30)
                d = np.array([math.cos(ang), math.sin(ang)])
                point = c + d * max(float(np.max(rel @ d)) - 0.012, 0.0)  # just inside the outer wall
                near = np.linalg.norm(shape.points[:, :2] - point, axis=1) < 0.02
                top = float(shape.points[near, 2].max()) if near.any() else float(hi[2])  # the rim here (tilted bowls)
                z = top - 0.012
                score = (
                    min(self.clearance(neighbours, point, ang, z), 0.03)
                    - 0.004 * abs(grasp_yaw(ang))  # wrist rotation
                    - 0.15 * float(np.linalg.norm(point - base))  # reach: the near side of far bowls
                )
                candidates.append((score, ang, point, z))
        if not candidates:
            raise UnsupportedTaskError(f"{self.env.info.name}: no feasible grasp for {name!r}")
        rim = width > MAX_GRIPPER_WIDTH  # rim grasps have a side (2 pi periodic), centre grasps only an axis (pi)

        def apart(phi: float, a: float) -> float:
            return abs(wrap_angle(phi - a)) if rim else abs(wrap_angle(2 * (phi - a))) / 2

        for a in avoid:  # directions that already failed, and their neighbours
            candidates = [
                (sc - 0.05 * max(0.0, 1.0 - apart(phi, a) / math.radians(65)), phi, p, z)
                for sc, phi, p, z in candidates
            ]
        score, close_dir, point_xy, z = max(candidates, key=lambda c: c[0])
        yaw = grasp_yaw(close_dir)
        return Grasp(np.array([point_xy[0], point_xy[1], z]), yaw, float(hi[2]) + 0.07, close_dir)
