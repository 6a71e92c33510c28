"""A scripted pick-and-place expert for LIBERO tasks, from privileged simulator state.

The expert reads the task's BDDL goal (``(In obj region)`` / ``(On obj target)`` conjunctions), the object
poses and the collision geometry from the simulator, and drives the OSC_POSE controller through waypoints:

1. *approach*: above the grasp point at a safe height, gripper open, wrist yawed so the fingers (which close
   along the end effector's y axis) close across the object's narrowest horizontal extent;
2. *descend*, *close* (10 steps), *lift*; if the object did not rise with the hand it re-grasps (3 tries);
3. *carry* above the target (higher than everything in between), *lower* until the held object's bottom is
   just above the target's top, *release*, *retreat*; then the next goal term, then wait for the env's success.

Each phase is one small method of :class:`WaypointExpert` (the table :attr:`WaypointExpert.PHASES`), its
thresholds the fields of :class:`ExpertTolerances`. Scene queries and grasp planning live in
:mod:`lightning_vrob.sim.grasp`: objects narrower than the gripper (cans, boxes, bottles) are grasped at their
centre; wider ones (bowls, plates) at the rim nearest the robot, fingers across the wall. Goals that need
articulation (open/close drawers, turn knobs, put something inside a closed cabinet or microwave) raise
:class:`UnsupportedTaskError`.

Actions are the env's 7-d OSC_POSE deltas in [-1, 1]: the position error / 5 cm and the orientation error /
0.5 rad (world frame), speed-limited, gripper -1 open / +1 close. Physics is deterministic, so the action list
of a successful episode replays to the same success (this is what the rollout tests use).

Example::

    from lightning_vrob.sim import make_env
    from lightning_vrob.sim.expert import run_expert

    env = make_env("libero_object", 0, render=False)
    ep = run_expert(env, init_state=0)
    print(ep.success, ep.steps)
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from lightning_vrob._checks import is_int, is_real
from lightning_vrob.sim._mujoco import mat_to_axis_angle, quat_xyzw_to_mat, rot_z
from lightning_vrob.sim.envs import WAIT_ACTION, SimEnv
from lightning_vrob.sim.grasp import Grasp, PickPlace, Scene, UnsupportedTaskError, plan_pick_place

__all__ = [
    "ExpertEpisode",
    "ExpertReplayPolicy",
    "ExpertTolerances",
    "PickPlace",
    "UnsupportedTaskError",
    "WaypointExpert",
    "plan_pick_place",
    "record_expert_actions",
    "run_expert",
]

_POS_SCALE = 0.05  # metres per unit action (OSC_POSE output_max)
_ROT_SCALE = 0.5  # radians per unit action
_R_DOWN = np.diag([1.0, -1.0, -1.0])  # end effector pointing down, x forward


@dataclass
class ExpertEpisode:
    """One expert episode (recorded from after the wait steps).

    Attributes:
        success: the env's success check passed within the step limit.
        steps: policy steps taken.
        actions: (N, 7) float64 actions.
        states: (N, D) flattened MuJoCo states *before* each action (LIBERO's ``states``).
        ee_states: (N, 6) ee position + axis-angle before each action.
        gripper_states: (N, 2) finger joint positions.
        joint_states: (N, 7) arm joint positions.
        robot_states: (N, 9) gripper qpos + ee pos + ee quat (LIBERO's ``robot_states``).
        init_state: the flattened init state the episode started from.
        final_state: the state after the last action.
        error: why the expert gave up ("" when it did not).
        executed_actions: (N, 7) actions the env executed: ``actions`` plus the injected noise (equal to
            ``actions`` when ``action_noise`` is 0).
    """

    success: bool
    steps: int
    actions: np.ndarray
    states: np.ndarray
    ee_states: np.ndarray
    gripper_states: np.ndarray
    joint_states: np.ndarray
    robot_states: np.ndarray
    init_state: np.ndarray
    final_state: np.ndarray
    error: str = ""
    executed_actions: np.ndarray | None = None


@dataclass(frozen=True)
class ExpertTolerances:
    """When the expert moves from one phase to the next (metres, radians, steps): the thresholds of its table.

    The defaults are the values the expert's demonstrations were recorded with (50/50 on libero_object).

    Raises:
        ValueError: a field that is not a finite number > 0 (an int >= 1 for step counts).
    """

    # approach: hover above the grasp point with the wrist yawed for the grasp
    approach_dist: float = 0.015  #: close enough to the hover point ...
    approach_yaw: float = 0.08  #: ... and to the grasp yaw (rad)
    approach_rough_after: int = 40  #: after this many steps, a looser pose will do:
    approach_rough_dist: float = 0.03
    approach_rough_yaw: float = 0.15
    approach_stall_window: int = 10  #: no progress over this many steps ...
    stall_progress: float = 0.002  #: ... (less than this) a few cm off: descend, which servos further
    approach_stall_dist: float = 0.06
    approach_timeout: int = 80
    rise_margin: float = 0.03  #: rise straight up first when lower than the hover height minus this
    # descend onto the grasp point
    descend_stall_window: int = 8
    grasp_dist: float = 0.008  #: at the grasp point
    grasp_stall_height: float = 0.015  #: stalled this close above it is good enough
    descend_timeout: int = 60
    slow_radius: float = 0.04  #: half speed this close to a descent's target
    # close, lift
    close_steps: int = 10
    lift_check_after: int = 6  #: from this step of the lift, ...
    lift_hand_rise: float = 0.05  #: ... a hand that rose this much ...
    lift_object_rise: float = 0.02  #: ... with an object that rose less than this means a failed grasp
    lift_dist: float = 0.02
    lift_timeout: int = 80
    carry_clearance: float = 0.04  #: the held object's bottom clears everything on the way by this much
    release_gap: float = 0.015  #: release with the object's bottom this far above the target's top
    # carry, lower, release, retreat
    carry_dist: float = 0.015
    carry_timeout: int = 120
    drop_tolerance: float = 0.025  #: the object hangs from the hand within this of the height it was lifted at
    lower_dist: float = 0.012
    lower_timeout: int = 60
    release_steps: int = 8
    retreat_rise: float = 0.08
    retreat_margin: float = 0.02
    retreat_timeout: int = 25
    # after the last goal term
    verify_wait: int = 15  #: steps to wait for the env's success before redoing an unmet term

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in (int, "int"):
                if not is_int(value, 1):
                    raise ValueError(f"{f.name}: expected an int >= 1 (steps), got {value!r}")
            elif not is_real(value, 0, lo_open=True):
                raise ValueError(f"{f.name}: expected a finite number > 0, got {value!r}")


@dataclass
class WaypointExpert:
    """Closed-loop scripted expert; call :meth:`act` once per env step after ``env.reset``.

    The expert is a table of phases (:attr:`PHASES`): each phase is a small method that returns the action for
    this step and decides, with the thresholds of :class:`ExpertTolerances`, whether to move to the next phase
    (:meth:`_goto`), re-grasp (:meth:`_regrasp`) or give up (:meth:`_fail`).

    Args:
        env: the adapter (privileged access to ``env.sim`` and ``env.raw_env``).
        max_regrasps: grasp attempts per object before giving up.
        max_redo: times an unmet goal term is picked and placed again after the plan ran through.
        speed: largest end-effector goal offset per step, in units of 5 cm.
        tolerances: the phase-transition thresholds.

    Attributes:
        error: set when the expert gives up (it then only sends no-op actions).
    """

    #: phase -> the method acting in it, in the order a goal term goes through them
    PHASES: ClassVar[dict[str, str]] = {
        "approach": "_approach",
        "descend": "_descend",
        "close": "_close",
        "lift": "_lift",
        "carry": "_carry",
        "lower": "_lower",
        "release": "_release",
        "retreat": "_retreat",
    }

    env: SimEnv
    max_regrasps: int = 3
    max_redo: int = 2
    speed: float = 1.0
    tolerances: ExpertTolerances = field(default_factory=ExpertTolerances)
    error: str = ""
    _plan: list[PickPlace] = field(default_factory=list)
    _scene: Scene | None = None
    _idx: int = 0
    _phase: str = "approach"
    _count: int = 0
    _tries: int = 0
    _grasp: Grasp | None = None
    _obj_z0: float = 0.0
    _offset: np.ndarray | None = None
    _carry_z: float = 0.0
    _release_z: float = 0.0
    _target_xy: np.ndarray | None = None
    _retreat_z: float = 0.0
    _target_top: float = 0.0
    _redo: int = 0
    _hold_dz: float = 0.0
    _failed_dirs: list[float] = field(default_factory=list)
    _hist: list[float] = field(default_factory=list)  # progress of the current phase (distance or height)
    _ierr: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if not isinstance(self.env, SimEnv):
            raise TypeError(f"env: expected a SimEnv, got {type(self.env).__name__}")
        if not isinstance(self.tolerances, ExpertTolerances):
            raise TypeError(f"tolerances: expected an ExpertTolerances, got {type(self.tolerances).__name__}")
        self._scene = Scene(self.env)
        self._plan = plan_pick_place(self.env)
        self.reset()

    def reset(self) -> None:
        """Start over at the first goal term (call after ``env.reset``)."""
        self._idx, self._phase, self._count, self._tries = 0, "approach", 0, 0
        self._grasp, self._offset, self.error = None, None, ""
        self._failed_dirs, self._hist, self._ierr, self._redo = [], [], np.zeros(3), 0

    @property
    def finished(self) -> bool:
        """All goal terms executed (the env may still need a few steps to report success)."""
        return self._idx >= len(self._plan)

    @property
    def phase(self) -> str:
        """The current phase (a key of :attr:`PHASES`)."""
        return self._phase

    # ------------------------------------------------------------ control
    def _servo(
        self, obs: dict[str, Any], target: np.ndarray, yaw: float, grip: float, speed: float | None = None
    ) -> np.ndarray:
        pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        rot = quat_xyzw_to_mat(obs["robot0_eef_quat"])
        err = np.asarray(target, dtype=np.float64) - pos
        # integral term near the target: OSC without one settles 1-2 cm short near the edge of the workspace
        if np.linalg.norm(err) < 0.05:
            self._ierr = np.clip(self._ierr + err, -0.12, 0.12)
        dpos = (err + 0.25 * self._ierr) / _POS_SCALE
        limit = self.speed if speed is None else speed
        n = float(np.linalg.norm(dpos))
        if n > limit:
            dpos *= limit / n
        r_err = (rot_z(yaw) @ _R_DOWN) @ rot.T
        drot = np.clip(mat_to_axis_angle(r_err) / _ROT_SCALE, -1.0, 1.0)
        return np.concatenate([dpos, drot, [grip]])

    def _slow_near(self, obs: dict[str, Any], target: np.ndarray) -> float:
        """Full speed far from ``target``, half speed within ``slow_radius`` (contact-rich end of a descent)."""
        return self.speed if self._dist(obs, target) > self.tolerances.slow_radius else 0.5 * self.speed

    @staticmethod
    def _dist(obs: dict[str, Any], target: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(obs["robot0_eef_pos"]) - target))

    def _yaw_err(self, obs: dict[str, Any], yaw: float) -> float:
        rot = quat_xyzw_to_mat(obs["robot0_eef_quat"])
        return float(np.linalg.norm(mat_to_axis_angle((rot_z(yaw) @ _R_DOWN) @ rot.T)))

    def _stalled(self, window: int) -> bool:
        """The tracked progress changed by less than ``stall_progress`` over the last ``window`` steps."""
        h = self._hist
        return len(h) > window and h[-(window + 1)] - h[-1] < self.tolerances.stall_progress

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """The next action (7,) for the current robosuite observation dict."""
        if self.error:
            return WAIT_ACTION.copy()
        if self.finished:
            return self._verify()
        step = self._plan[self._idx]
        pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        self._count += 1
        method = self.PHASES.get(self._phase)
        if method is None:
            raise RuntimeError(f"unknown expert phase {self._phase!r}")
        return getattr(self, method)(obs, step, pos)

    # ------------------------------------------------------------ phases: (obs, goal term, hand position) -> action
    def _approach(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        tol = self.tolerances
        if self._grasp is None:
            self._grasp = self._scene.plan_grasp(step.obj, tuple(self._failed_dirs))
            self._obj_z0 = float(self._scene.obj_pos(step.obj)[2])
            self._count = 0
        g = self._grasp
        above = np.array([g.point[0], g.point[1], g.approach_z])
        dist = self._dist(obs, above)
        self._hist.append(dist)
        near = dist < tol.approach_dist and self._yaw_err(obs, g.yaw) < tol.approach_yaw
        roughly = (
            self._count > tol.approach_rough_after
            and dist < tol.approach_rough_dist
            and self._yaw_err(obs, g.yaw) < tol.approach_rough_yaw
        )
        stalled = self._stalled(tol.approach_stall_window) and dist < tol.approach_stall_dist
        if near or roughly or stalled:
            return self._goto("descend", obs, g.point, g.yaw, -1.0)
        if self._count > tol.approach_timeout:
            return self._fail("could not reach the approach pose")
        # rise first when low, so the hand does not sweep through objects
        tgt = above if pos[2] > g.approach_z - tol.rise_margin else np.array([pos[0], pos[1], g.approach_z])
        return self._servo(obs, tgt, g.yaw, -1.0)

    def _descend(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        tol, g = self.tolerances, self._grasp
        self._hist.append(float(pos[2]))
        stalled = self._stalled(tol.descend_stall_window)
        if self._dist(obs, g.point) < tol.grasp_dist or (stalled and pos[2] - g.point[2] < tol.grasp_stall_height):
            return self._goto("close", obs, g.point, g.yaw, 1.0)
        if stalled or self._count > tol.descend_timeout:
            return self._regrasp(obs, f"blocked {pos[2] - g.point[2]:.3f} m above the grasp point")
        return self._servo(obs, g.point, g.yaw, -1.0, speed=self._slow_near(obs, g.point))

    def _close(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        g = self._grasp
        if self._count >= self.tolerances.close_steps:
            return self._goto("lift", obs, g.point, g.yaw, 1.0)
        return self._servo(obs, g.point, g.yaw, 1.0)

    def _lift(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        tol, g, scene = self.tolerances, self._grasp, self._scene
        if self._count == 1:
            self._target_xy, bottom_clear = scene.target_geometry(step)
            self._target_top = bottom_clear
            rel_bottom = float(scene.shape(step.obj).lo[2]) - float(pos[2])
            clear = max(scene.scene_top(step.obj), bottom_clear) + tol.carry_clearance
            self._carry_z = max(clear - rel_bottom, g.approach_z)
        lift_to = np.array([g.point[0], g.point[1], self._carry_z])
        risen = float(scene.obj_pos(step.obj)[2]) - self._obj_z0
        if (
            self._count > tol.lift_check_after
            and pos[2] - g.point[2] > tol.lift_hand_rise
            and risen < tol.lift_object_rise
        ):
            return self._regrasp(obs, "object did not rise with the gripper")
        if self._dist(obs, lift_to) < tol.lift_dist:
            obj_pos = scene.obj_pos(step.obj)
            self._offset = obj_pos[:2] - pos[:2]
            self._hold_dz = float(obj_pos[2] - pos[2])
            rel_bottom = float(scene.shape(step.obj).lo[2]) - float(pos[2])
            self._release_z = self._target_top + tol.release_gap - rel_bottom
            return self._goto("carry", obs, lift_to, g.yaw, 1.0)
        if self._count > tol.lift_timeout:
            return self._regrasp(obs, "lift timed out")
        return self._servo(obs, lift_to, g.yaw, 1.0)

    def _carry(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        tol, g = self.tolerances, self._grasp
        tgt_xy = self._target_xy - self._offset
        tgt = np.array([tgt_xy[0], tgt_xy[1], self._carry_z])
        if self._dropped(step, pos):
            return self._regrasp(obs, "object dropped while carrying")
        if self._dist(obs, tgt) < tol.carry_dist:
            return self._goto("lower", obs, tgt, g.yaw, 1.0)
        if self._count > tol.carry_timeout:
            return self._fail("carry timed out")
        return self._servo(obs, tgt, g.yaw, 1.0)

    def _lower(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        tol, g = self.tolerances, self._grasp
        if self._count > 1 and self._dropped(step, pos):
            return self._regrasp(obs, "object slipped while lowering")
        self._track_offset(step, pos)
        tgt_xy = self._target_xy - self._offset
        tgt = np.array([tgt_xy[0], tgt_xy[1], min(self._release_z, self._carry_z)])
        if self._dist(obs, tgt) < tol.lower_dist or self._count > tol.lower_timeout:
            return self._goto("release", obs, tgt, g.yaw, -1.0)
        return self._servo(obs, tgt, g.yaw, 1.0, speed=self._slow_near(obs, tgt))

    def _release(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        g = self._grasp
        if self._count >= self.tolerances.release_steps:
            return self._goto("retreat", obs, pos, g.yaw, -1.0)
        return self._servo(obs, pos, g.yaw, -1.0, speed=0.0)

    def _retreat(self, obs: dict[str, Any], step: PickPlace, pos: np.ndarray) -> np.ndarray:
        tol, g = self.tolerances, self._grasp
        up = np.array([pos[0], pos[1], max(self._carry_z, pos[2])])
        if self._count == 1:
            self._retreat_z = float(pos[2]) + tol.retreat_rise
        up[2] = self._retreat_z
        if pos[2] >= self._retreat_z - tol.retreat_margin or self._count > tol.retreat_timeout:
            self._idx += 1  # the next goal term
            self._phase, self._count, self._tries, self._grasp = "approach", 0, 0, None
            self._failed_dirs, self._hist, self._ierr = [], [], np.zeros(3)
        return self._servo(obs, up, g.yaw, -1.0)

    # ------------------------------------------------------------ transitions and checks
    def _dropped(self, step: PickPlace, pos: np.ndarray) -> bool:
        """The held object no longer hangs from the hand at the height it was lifted with."""
        hang = float(self._scene.obj_pos(step.obj)[2] - pos[2])
        return abs(hang - self._hold_dz) > self.tolerances.drop_tolerance

    def _track_offset(self, step: PickPlace, pos: np.ndarray) -> None:
        """Follow the held object's offset from the hand while lowering (objects held at the rim turn).

        Not while carrying: a swinging object lags the hand, and chasing that offset runs away.
        """
        now = self._scene.obj_pos(step.obj)[:2] - pos[:2]
        self._offset = now if self._offset is None else 0.85 * self._offset + 0.15 * now

    def _term_done(self, step: PickPlace) -> bool | None:
        inner = self.env.raw_env
        check = getattr(inner, "_eval_predicate", None)
        if check is None:
            return None
        try:
            return bool(check([step.relation, step.obj, step.target]))
        except Exception:  # noqa: BLE001 - a predicate the env cannot evaluate alone
            return None

    def _verify(self) -> np.ndarray:
        """After the last term: if the env has not reported success within ``verify_wait`` steps, redo a term."""
        self._count += 1
        if self._count < self.tolerances.verify_wait or self._redo >= self.max_redo:
            return WAIT_ACTION.copy()
        for i, step in enumerate(self._plan):
            if self._term_done(step) is False:
                self._redo += 1
                self._idx, self._phase, self._count, self._tries, self._grasp = i, "approach", 0, 0, None
                self._failed_dirs, self._hist, self._ierr, self._offset = [], [], np.zeros(3), None
                break
        return WAIT_ACTION.copy()

    def _goto(self, phase: str, obs: dict[str, Any], target: np.ndarray, yaw: float, grip: float) -> np.ndarray:
        self._phase, self._count = phase, 0
        self._hist = []
        self._ierr = np.zeros(3)
        return self._servo(obs, target, yaw, grip)

    def _regrasp(self, obs: dict[str, Any], why: str) -> np.ndarray:
        self._tries += 1
        if self._tries >= self.max_regrasps:
            return self._fail(f"{why} ({self._tries} tries)")
        pos = np.asarray(obs["robot0_eef_pos"])
        yaw = self._grasp.yaw if self._grasp is not None else 0.0
        if self._grasp is not None:
            self._failed_dirs.append(self._grasp.close_dir)
        self._phase, self._count, self._grasp = "approach", 0, None
        self._hist, self._ierr = [], np.zeros(3)
        return self._servo(obs, pos, yaw, -1.0, speed=0.0)

    def _fail(self, why: str) -> np.ndarray:
        self.error = f"{self._plan[self._idx].obj}: {why}" if not self.finished else why
        return WAIT_ACTION.copy()


def run_expert(
    env: SimEnv,
    init_state: int | np.ndarray,
    *,
    seed: int = 0,
    max_steps: int | None = None,
    on_step: Callable[[SimEnv, int], None] | None = None,
    settle_steps: int = 0,
    action_noise: float = 0.0,
    noise_seed: int | None = None,
) -> ExpertEpisode:
    """Run the expert for one episode (no rendering unless ``on_step`` renders).

    The episode follows the evaluation protocol: ``env.reset(init_state)`` (with its 10 no-op wait steps), then
    expert actions until the env reports success or ``max_steps`` (default the suite's limit). Recording starts
    after the wait steps, like LIBERO's demos.

    With ``action_noise > 0`` the demonstration is noise-injected (DART, Laskey et al. 2017): the env executes
    ``clip(a + n, -1, 1)`` with ``n ~ N(0, action_noise^2)`` on the six arm dimensions (the gripper command is
    never perturbed), while ``ep.actions`` stores the clean expert action ``a`` the expert chose in the recorded
    state. The expert is closed loop, so it reacts to (and corrects) the drift the noise caused: the data then
    shows how to recover from states off the clean expert's path. ``ep.executed_actions`` holds what was executed.

    Args:
        env: the adapter.
        init_state: init state index or flattened state.
        seed: reset seed.
        max_steps: step limit (default ``env.max_steps``).
        on_step: called as ``on_step(env, t)`` before action ``t`` (e.g. to render).
        settle_steps: extra steps after success, recorded (0 = stop at the first success, like the evaluation).
        action_noise: std of the Gaussian noise added to the executed arm actions (env action units, where 1 is
            5 cm / 0.5 rad per step); 0 (default) runs the clean expert.
        noise_seed: seeds the noise; None derives it from ``seed`` and the init state, so every demo of a task
            draws its own reproducible noise.

    Returns:
        The :class:`ExpertEpisode`.

    Raises:
        ValueError: ``action_noise`` not a finite number >= 0, or ``noise_seed`` not None or an int >= 0.
    """
    noise_rng = _noise_rng(action_noise, noise_seed, seed, init_state)
    obs = env.reset(init_state, seed=seed)
    init = env.get_state()
    expert = WaypointExpert(env)
    limit = env.max_steps if max_steps is None else int(max_steps)
    actions, executed, states, ee, grip, joints, robot = [], [], [], [], [], [], []
    success = False
    extra = 0
    for t in range(limit):
        if on_step is not None:
            on_step(env, t)
        states.append(env.get_state())
        p = env.proprio(obs)
        ee.append(p[:6].astype(np.float64))
        grip.append(np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64))
        joints.append(np.asarray(obs["robot0_joint_pos"], dtype=np.float64))
        robot.append(
            np.concatenate([obs["robot0_gripper_qpos"], obs["robot0_eef_pos"], obs["robot0_eef_quat"]]).astype(
                np.float64
            )
        )
        action = expert.act(obs)
        actions.append(action)
        if noise_rng is not None:
            executed_action = action.copy()
            executed_action[:6] = np.clip(action[:6] + noise_rng.normal(0.0, action_noise, 6), -1.0, 1.0)
        else:
            executed_action = action
        executed.append(executed_action)
        obs, ok = env.step(executed_action)
        success = success or ok
        if success:
            extra += 1
            if extra > settle_steps:
                break
        if expert.error and not success:
            break
    stack = lambda xs, d: np.stack(xs) if xs else np.zeros((0, d))  # noqa: E731
    return ExpertEpisode(
        success=bool(success),
        steps=len(actions),
        actions=stack(actions, 7),
        executed_actions=stack(executed, 7),
        states=stack(states, init.size),
        ee_states=stack(ee, 6),
        gripper_states=stack(grip, 2),
        joint_states=stack(joints, 7),
        robot_states=stack(robot, 9),
        init_state=init,
        final_state=env.get_state(),
        error="" if success else (expert.error or f"no success within {limit} steps"),
    )


def _noise_rng(
    action_noise: float, noise_seed: int | None, seed: int, init_state: int | np.ndarray
) -> np.random.Generator | None:
    """The generator of the injected action noise, or None for the clean expert."""
    if not is_real(action_noise, 0, numpy=True):
        raise ValueError(f"action_noise: expected a finite number >= 0 (env action units), got {action_noise!r}")
    if noise_seed is not None and not is_int(noise_seed, 0, numpy=True):
        raise ValueError(f"noise_seed: expected None or an int >= 0, got {noise_seed!r}")
    if action_noise == 0:
        return None
    if noise_seed is not None:
        return np.random.default_rng(int(noise_seed))
    if is_int(init_state, numpy=True):
        where = int(init_state)
    else:  # a flattened state: its bytes name it
        where = zlib.crc32(np.ascontiguousarray(init_state, dtype=np.float64).tobytes())
    return np.random.default_rng([int(seed) % (2**63), where, _NOISE_STREAM])


_NOISE_STREAM = 0x44415254  # "DART": keeps the noise stream apart from other generators seeded with (seed, init)


class ExpertReplayPolicy:
    """A policy that replays recorded action sequences, one per episode, through the rollout runner.

    It reads which episode each batch row belongs to from the runner's ``set_rollout_context`` hook, and returns
    the next ``chunk`` recorded actions of that episode (no-op actions after the end). Physics is deterministic,
    so replaying the expert's actions reproduces the expert's outcome: an end-to-end check of the runner.

    Args:
        actions: ``EpisodeSpec.key`` -> (N, 7) actions (see :func:`record_expert_actions`).
        chunk: actions returned per call (T).

    Raises:
        KeyError: at call time, for an episode with no recorded actions.
    """

    def __init__(self, actions: dict[str, np.ndarray], chunk: int = 8) -> None:
        if not is_int(chunk, 1):
            raise ValueError(f"chunk: expected an int >= 1, got {chunk!r}")
        self.actions = {k: np.asarray(v, dtype=np.float64).reshape(-1, 7) for k, v in actions.items()}
        self.chunk = chunk
        self._contexts: list[Any] = []
        self.calls = 0

    def set_rollout_context(self, contexts: list[Any]) -> None:
        self._contexts = list(contexts)

    def predict_action_chunk(self, views: Any, instruction: list[str], proprio: Any = None) -> np.ndarray:
        if len(self._contexts) != len(instruction):
            raise RuntimeError(
                f"ExpertReplayPolicy: got {len(instruction)} rows but {len(self._contexts)} rollout contexts; "
                "it only works inside lightning_vrob.sim.rollout.run_episodes"
            )
        self.calls += 1
        out = np.tile(WAIT_ACTION, (len(instruction), self.chunk, 1))
        for row, ctx in enumerate(self._contexts):
            seq = self.actions[ctx.spec.key]
            part = seq[ctx.step : ctx.step + self.chunk]
            out[row, : len(part)] = part
        return out


def record_expert_actions(
    specs: Any, *, max_steps: int | None = None
) -> tuple[dict[str, np.ndarray], dict[str, ExpertEpisode]]:
    """Run the expert (no rendering) on clean episode specs and return their action sequences.

    Args:
        specs: ``EpisodeSpec`` objects (condition ``clean``).
        max_steps: step limit override.

    Returns:
        (``spec.key`` -> (N, 7) actions, ``spec.key`` -> :class:`ExpertEpisode`).
    """
    from lightning_vrob.sim.envs import make_env

    by_task: dict[tuple[str, int], list[Any]] = {}
    for s in specs:
        if s.condition != "clean":
            raise ValueError(f"specs: the expert is recorded on clean episodes, got condition {s.condition!r}")
        by_task.setdefault((s.suite, s.task_id), []).append(s)
    actions, episodes = {}, {}
    for (suite, task_id), group in by_task.items():
        env = make_env(suite, task_id, render=False)
        try:
            for s in group:
                ep = run_expert(env, s.init_state, seed=s.seed, max_steps=max_steps)
                actions[s.key], episodes[s.key] = ep.actions, ep
        finally:
            env.close()
    return actions, episodes
