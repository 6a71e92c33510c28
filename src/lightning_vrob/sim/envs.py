"""Simulator adapters: LIBERO suites (and any robosuite task) behind one small protocol.

The adapter hides what every evaluation and data-generation loop otherwise repeats by hand:

- the standard LIBERO protocol: fixed init states per task, 10 no-op wait steps
  (``[0, 0, 0, 0, 0, 0, -1]``) after every reset, per-suite step limits (``libero_spatial`` 220,
  ``libero_object`` 280, ``libero_goal`` 300, ``libero_10`` 520), success from the env's own check;
- the batch contract's view names: ``agentview`` -> ``third``, ``robot0_eye_in_hand`` -> ``wrist``, rotated
  upright (``[::-1, ::-1]``) exactly once; the instruction comes from the BDDL ``:language`` field;
- cost: physics steps never render (``use_camera_obs=False``); frames are rendered only when asked for with
  :meth:`SimEnv.render`, with MSAA and reflections off; ``hard_reset=False`` makes a reset + init state
  0.05-0.5 s instead of 3.5-6 s;
- correctness: renders never return stale frames (an env freed by the GC later used to delete a newer env's
  GL framebuffer and detach its EGL context: see :mod:`lightning_vrob.sim._render`); env-shift edits of the
  model are undone before the next episode (with ``hard_reset=False`` they would otherwise leak into it); and
  robosuite state that a soft reset keeps (the gripper's command) is cleared, so an episode is bit-identical
  whatever the env ran before.

Example::

    from lightning_vrob.sim import make_env

    env = make_env("libero_object", 0, image_size=128)
    env.reset(init_state=0)                 # init state 0, then 10 wait steps
    frames = env.render()                   # {"third": (128,128,3) uint8, "wrist": ...}, upright
    state, success = env.step([0, 0, -0.5, 0, 0, 0, -1])
    env.close()

Env shifts (``sim.shifts``) plug in through an object with hooks, all optional:
``after_reset(env, rng)`` (edit the model/state after the init state is set, before the wait steps; ``env`` is
the :class:`SimEnv`, whose ``.env`` is the robosuite env), ``transform_obs(frames) -> frames`` (on the upright
uint8 frames, keyed both by view name ``"third"``/``"wrist"`` and by robosuite observation name
``"agentview_image"``/``"robot0_eye_in_hand_image"``), ``transform_instruction(str) -> str``, and
``undo(env)`` (called before the next reset, before the adapter's own snapshot restore).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob.conditions import ALL_LIBERO_SUITES
from lightning_vrob.sim._lod import MeshDetailReport, mesh_detail_tag, parse_mesh_detail, reduce_visual_meshes
from lightning_vrob.sim._mujoco import ModelSnapshot, model_snapshot, quat_xyzw_to_axis_angle
from lightning_vrob.sim._physics import single_forward_step
from lightning_vrob.sim._render import (
    attach_offscreen_renderer,
    close_at_exit,
    configure_fast_rendering,
    ensure_gl_backend,
    free_render_context,
    hidden_geoms,
    make_current,
    out_of_view_geoms,
)
from lightning_vrob.sim.tasks import (  # the task table, re-exported under this module's public names
    SUITE_MAX_STEPS,
    SuiteFactory,
    TaskInfo,
    libero_init_states,
    libero_task_info,
    num_tasks,
    register_suite,
    registered_suites,
    require_libero,
    suite_factory,
    task_info,
)

__all__ = [
    "ACTION_DIM",
    "DEFAULT_CAMERAS",
    "NUM_WAIT_STEPS",
    "PROPRIO_DIM",
    "SUITE_MAX_STEPS",
    "WAIT_ACTION",
    "EnvShift",
    "SimEnv",
    "SuiteFactory",
    "TaskInfo",
    "libero_init_states",
    "libero_task_info",
    "make_env",
    "num_tasks",
    "register_suite",
    "task_info",
]

ensure_gl_backend()

NUM_WAIT_STEPS: int = 10
"""No-op steps after every reset so that dropped objects settle (the conventional LIBERO protocol)."""

WAIT_ACTION: np.ndarray = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
"""The no-op action: zero end-effector delta, gripper open."""

DEFAULT_CAMERAS: dict[str, str] = {"third": "agentview", "wrist": "robot0_eye_in_hand"}
"""Batch-contract view name -> MuJoCo camera name."""

ACTION_DIM: int = 7
PROPRIO_DIM: int = 8


@runtime_checkable
class EnvShift(Protocol):
    """What :class:`SimEnv` calls on an env shift (every hook is optional on the object)."""

    def after_reset(self, env: SimEnv, rng: np.random.Generator) -> None: ...

    def transform_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def transform_instruction(self, instruction: str) -> str: ...


def _check_flag(value: Any, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: expected a bool, got {value!r}")
    return bool(value)


class SimEnv:
    """Adapter over a robosuite env: reset to fixed init states, step without rendering, render on demand.

    Use :func:`make_env` (LIBERO suites and registered suites) or :meth:`from_robosuite` (any robosuite task)
    rather than the constructor.

    Args:
        build: zero-argument callable that builds the robosuite env (``MujocoEnv``); called again when the env
            must be rebuilt (a shift changed texture pixels).
        info: the task description.
        init_states: fixed init states (N, D), or None when ``reset(init_state=k)`` means "seed k".
        image_size: rendered frame height and width.
        cameras: view name -> MuJoCo camera name.
        fast_render: MSAA and reflections off.
        frustum_cull: leave geoms the camera cannot see out of each frame's scene (same pixels, less vertex work:
            ``sim._render.out_of_view_geoms``; ``benchmarks/sim_speedups.py``). Settable after construction.
        single_forward: one forward computation per physics substep instead of robosuite's three (``mj_step1``
            before the controller, ``mj_step2`` after; same states bit for bit, ``sim._physics``;
            ``benchmarks/sim_speedups.py``). Settable after construction.
        wait_steps: default number of no-op steps after a reset.
        hard_reset: rebuild the env (model from XML, sim, controllers, render context) at every reset, as LIBERO's
            default ``hard_reset=True`` does; False (default) reuses the model (``sim.reset()``, ~0.3 s instead of
            3.5-6 s), with model edits undone and robosuite's leftover gripper command cleared. Both give the same
            state and frames (``benchmarks/reset_check.py``). Settable after construction (``env.hard_reset``).
        mesh_detail: ``"full"`` / None (default: meshes as authored) or a face budget per visual mesh: every mesh
            only non-colliding geoms use is decimated to at most that many faces at build (``sim._lod``; collision
            meshes, inertias and trajectories unchanged bit for bit). A render setting that is part of the
            protocol: data generated at one detail records it and evaluation checks it. Settable after
            construction (``env.mesh_detail = 1000``; going back to ``"full"`` rebuilds the env).

    Raises:
        ValueError: ``image_size`` not a positive int, ``cameras`` empty or naming a camera the scene lacks,
            ``mesh_detail`` neither ``"full"`` nor an int >= 16.
    """

    def __init__(
        self,
        build: Callable[[], Any],
        info: TaskInfo,
        *,
        init_states: np.ndarray | None = None,
        image_size: int = 128,
        cameras: Mapping[str, str] | None = None,
        fast_render: bool = True,
        frustum_cull: bool = True,
        single_forward: bool = True,
        wait_steps: int = NUM_WAIT_STEPS,
        hard_reset: bool = False,
        mesh_detail: int | str | None = None,
    ) -> None:
        if not is_int(image_size, 8, numpy=True):
            raise ValueError(f"image_size: expected an int >= 8, got {image_size!r}")
        if not is_int(wait_steps, 0, numpy=True):
            raise ValueError(f"wait_steps: expected an int >= 0, got {wait_steps!r}")
        cameras = dict(DEFAULT_CAMERAS if cameras is None else cameras)
        if not cameras:
            raise ValueError("cameras: expected at least one view -> camera entry, got none")
        self._build = build
        self.info = info
        self.init_states = None if init_states is None else np.asarray(init_states)
        self.image_size = int(image_size)
        self.cameras = cameras
        self.fast_render = bool(fast_render)
        self.frustum_cull = _check_flag(frustum_cull, "frustum_cull")
        self.single_forward = _check_flag(single_forward, "single_forward")
        self.wait_steps = int(wait_steps)
        self.hard_reset = _check_flag(hard_reset, "hard_reset")
        self._mesh_detail = parse_mesh_detail(mesh_detail)
        self.mesh_report: MeshDetailReport | None = None
        self.raw_env: Any = None
        self._shift: Any = None
        self._dirty = False
        self._steps = 0
        self._success = False
        self._last_obs: dict[str, Any] = {}
        self._instruction = info.instruction
        self._open()

    # ------------------------------------------------------------------ construction
    def _open(self) -> None:
        self.raw_env = self._build()
        sim = self.raw_env.sim
        self.mesh_report = None
        if self._mesh_detail is not None:  # before the render context uploads the meshes
            self._reduce_meshes()
        if getattr(self.raw_env, "_vrob_deferred_renderer", False):
            attach_offscreen_renderer(self.raw_env, msaa=not self.fast_render)
        missing = [c for c in self.cameras.values() if c not in _camera_names(sim.model)]
        if missing:
            names = _camera_names(sim.model)
            self.close()
            raise ValueError(f"cameras: camera(s) {missing} not in the scene; available: {names}")
        self._camera_ids = {v: sim.model.camera_name2id(c) for v, c in self.cameras.items()}
        rc = self.render_context
        if rc is not None and self.fast_render:
            configure_fast_rendering(rc)
        self._snapshot: ModelSnapshot | None = None  # taken after the first reset (see reset)
        self._dirty = False
        self._fresh = True  # built and not reset yet: what a hard reset would rebuild
        close_at_exit(self)

    @classmethod
    def from_robosuite(cls, env_name: str, **kwargs: Any) -> SimEnv:
        """Adapter over any robosuite task built with ``robosuite.make`` (OSC_POSE control, 20 Hz); ``reset(init_state=k)``
        seeds robosuite's own randomised placement with ``k``. Arguments: :func:`lightning_vrob.sim._robosuite.adapter`."""
        from lightning_vrob.sim._robosuite import adapter

        return adapter(cls, env_name, **kwargs)

    def _reduce_meshes(self) -> None:
        import mujoco

        self.mesh_report = reduce_visual_meshes(self.sim.model, self._mesh_detail)
        rc = self.render_context
        if rc is not None and self.mesh_report.changed_ids:  # a context made by the builder: re-upload
            make_current(rc)
            for mid in self.mesh_report.changed_ids:
                mujoco.mjr_uploadMesh(self.sim.model._model, rc.con, mid)

    @property
    def mesh_detail(self) -> str:
        """The render detail of the visual meshes: ``"full"`` or ``"faces<=N"`` (what data files record)."""
        return mesh_detail_tag(self._mesh_detail)

    @mesh_detail.setter
    def mesh_detail(self, value: int | str | None) -> None:
        budget = parse_mesh_detail(value)
        if budget == self._mesh_detail:
            return
        from_full = self._mesh_detail is None
        self._mesh_detail = budget
        if self.raw_env is None:
            return
        if from_full:  # the live model still holds the authored meshes: reduce them in place
            self._reduce_meshes()
        else:  # a detail is always made from the authored meshes (never a reduced mesh reduced again): rebuild
            self.close()
            self._open()

    # ------------------------------------------------------------------ properties
    @property
    def env(self) -> Any:
        """The wrapped robosuite env (so helpers that unwrap ``.env`` chains reach it)."""
        return self.raw_env

    @property
    def sim(self) -> Any:
        """The robosuite ``MjSim`` (``.model``, ``.data``, ``.forward()``, ``set_state_from_flattened``)."""
        return self.raw_env.sim

    @property
    def render_context(self) -> Any | None:
        """robosuite's offscreen ``MjRenderContext`` (``.con``, ``.scn``, ``.upload_texture(tex_id)``)."""
        return getattr(self.raw_env.sim, "_render_context_offscreen", None)

    @property
    def instruction(self) -> str:
        """The instruction of the current episode (after the shift's ``transform_instruction``)."""
        return self._instruction

    @property
    def max_steps(self) -> int:
        return self.info.max_steps

    @property
    def steps(self) -> int:
        """Policy steps taken since the last reset (wait steps not counted)."""
        return self._steps

    @property
    def succeeded(self) -> bool:
        """Whether the task succeeded at any step of this episode."""
        return self._success

    @property
    def done(self) -> bool:
        """Success or step limit reached."""
        return self._success or self._steps >= self.max_steps

    @property
    def last_obs(self) -> dict[str, Any]:
        """The robosuite observation dict (no images) after the last reset or step."""
        return self._last_obs

    # ------------------------------------------------------------------ episode
    def resolve_init_state(self, init_state: int | np.ndarray | None) -> np.ndarray | None:
        """Init state index -> flattened state (None/array pass through).

        Raises:
            ValueError: an index outside the task's init states, or an array of the wrong size.
        """
        if init_state is None:
            return None
        if is_int(init_state, numpy=True):
            if self.init_states is None:
                return None
            n = len(self.init_states)
            if not 0 <= int(init_state) < n:
                raise ValueError(f"init_state: expected an index in [0, {n}) for {self.info.name}, got {init_state}")
            return self.init_states[int(init_state)]
        state = np.asarray(init_state, dtype=np.float64)
        size = self.sim.get_state().flatten().size
        if state.ndim != 1 or state.size != size:
            raise ValueError(f"init_state: expected a flattened MuJoCo state of size {size}, got shape {state.shape}")
        return state

    def reset(
        self,
        init_state: int | np.ndarray | None = None,
        *,
        seed: int = 0,
        shift: Any = None,
        wait_steps: int | None = None,
        placement_seed: int | None = None,
    ) -> dict[str, Any]:
        """Start an episode: reset, set the init state, apply the shift, run the no-op wait steps.

        Args:
            init_state: index into the task's fixed init states, a flattened state, or None (robosuite's own
                randomised reset; for plain robosuite tasks an int is the placement seed).
            seed: seeds the shift's RNG (``numpy.random.default_rng(seed)``) and robosuite's global-numpy
                placement sampler.
            shift: an :class:`EnvShift`-like object, or None for the clean env.
            wait_steps: no-op steps (default: the adapter's ``wait_steps``, 10).
            placement_seed: with ``init_state=None``, seeds robosuite's placement sampler (LIBERO's own placement
                initializer) instead of ``seed``: a fresh start, reproducible, that no fixed init state has.

        Returns:
            The robosuite observation dict (proprio and object poses, no images).
        """
        from robosuite.utils.errors import RandomizationError

        if self._dirty:
            undo = getattr(self._shift, "undo", None)
            if undo is not None:
                undo(self)
            rc = self.render_context
            snap = self._snapshot
            if not self.hard_reset and snap is not None and snap.restore(self.sim.model._model, rc) < 0:  # textures
                self.close()
                self._open()
            self._dirty = False
        if self.hard_reset and not self._fresh:  # LIBERO's protocol: a fresh model and sim every episode
            self.close()
            self._open()
        self._fresh = False
        if placement_seed is not None and init_state is not None:
            raise ValueError(f"placement_seed: give it with init_state=None, got init_state={init_state!r}")
        if placement_seed is not None and not is_int(placement_seed, 0, numpy=True):
            raise ValueError(f"placement_seed: expected None or an int >= 0, got {placement_seed!r}")
        resolved = self.resolve_init_state(init_state)
        if placement_seed is not None:
            np.random.seed(int(placement_seed) % (2**32))
        elif resolved is None and isinstance(init_state, (int, np.integer)):
            np.random.seed(int(init_state))
        else:
            np.random.seed(int(seed) % (2**32))
        for attempt in range(20):
            try:
                obs = self.raw_env.reset()
                break
            except RandomizationError:
                if attempt == 19:
                    raise
        self._reset_hidden_state()
        if self._snapshot is None:
            # The model as a reset leaves it (robosuite's reset hides the sites: ``site_rgba``), registered as the
            # pristine model that shifts' edits are undone to (lightning_vrob.sim._mujoco.model_snapshot).
            self._snapshot = model_snapshot(self.sim.model._model, self.render_context)
        if resolved is not None:
            obs = self._set_flat_state(resolved)
        self._shift = shift
        self._instruction = self.info.instruction
        if shift is not None:
            self._dirty = True
            hook = getattr(shift, "after_reset", None)
            if hook is not None:
                hook(self, np.random.default_rng(int(seed)))
                self.sim.forward()
                obs = self._observations()
            text = getattr(shift, "transform_instruction", None)
            if text is not None:
                self._instruction = str(text(self._instruction))
        n_wait = self.wait_steps if wait_steps is None else int(wait_steps)
        for _ in range(n_wait):
            obs, _, _, _ = self.raw_env.step(WAIT_ACTION)
        self._steps = 0
        self._success = False
        self._last_obs = obs
        return obs

    def _reset_hidden_state(self) -> None:
        # robosuite keeps the gripper's speed-limited command (``current_action``) across soft resets; a rebuilt env
        # starts it at zero. Zero it so every episode starts like the first one of a fresh env (determinism does
        # not depend on which episodes a reused env ran before).
        for robot in getattr(self.raw_env, "robots", ()):
            grippers = getattr(robot, "gripper", None)
            for g in grippers.values() if isinstance(grippers, dict) else [grippers]:
                if g is not None and hasattr(g, "current_action"):
                    g.current_action = np.zeros_like(g.current_action)

    def _set_flat_state(self, state: np.ndarray) -> dict[str, Any]:
        # What LIBERO's ControlEnv.set_init_state does, on the inner env.
        self.sim.set_state_from_flattened(state)
        self.sim.forward()
        post = getattr(self.raw_env, "_post_process", None)
        if post is not None:
            post()
        return self._observations()

    def _observations(self) -> dict[str, Any]:
        self.raw_env._update_observables(force=True)
        return self.raw_env._get_observations()

    def step(self, action: Sequence[float] | np.ndarray) -> tuple[dict[str, Any], bool]:
        """One control step (20 Hz), no rendering.

        Args:
            action: 7 floats in [-1, 1]: end-effector delta position (x 5 cm), delta axis-angle (x 0.5 rad),
                gripper (-1 open, +1 close).

        Returns:
            (robosuite observation dict without images, success at this step).

        Raises:
            ValueError: the action does not have 7 finite entries.
        """
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != ACTION_DIM or not np.isfinite(a).all():
            raise ValueError(f"action: expected {ACTION_DIM} finite floats, got shape {a.shape}: {a}")
        if self.single_forward:
            obs, _, done, _ = single_forward_step(self.raw_env, a)
        else:
            obs, _, done, _ = self.raw_env.step(a)
        self._steps += 1
        success = self._check_success(done)
        self._success = self._success or success
        self._last_obs = obs
        return obs, success

    def _check_success(self, done: bool) -> bool:
        if self.info.bddl_file:  # LIBERO: ``done`` is the BDDL goal check
            return bool(done)
        return bool(self.raw_env._check_success())

    # ------------------------------------------------------------------ observation
    def render_raw(self, views: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Frames exactly as robosuite renders them (upside down; LIBERO stores these in its HDF5 files).

        Args:
            views: view names to render (default all of :attr:`cameras`).

        Returns:
            view -> (H, W, 3) uint8, freshly allocated.
        """
        import mujoco

        rc = self.render_context
        if rc is None:
            raise RuntimeError("render: this env was built without an offscreen renderer")
        names = list(self.cameras) if views is None else list(views)
        unknown = [v for v in names if v not in self._camera_ids]
        if unknown:
            raise ValueError(f"views: unknown view(s) {unknown}; this env has {list(self.cameras)}")
        make_current(rc)
        size = self.image_size
        if size > rc.con.offWidth or size > rc.con.offHeight:
            rc.update_offscreen_size(max(size, rc.con.offWidth), max(size, rc.con.offHeight))
        out = {}
        viewport = mujoco.MjrRect(0, 0, size, size)
        for v in names:
            rc.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            rc.cam.fixedcamid = self._camera_ids[v]
            cull = (
                out_of_view_geoms(rc.model, rc.data, self._camera_ids[v], scene=rc.scn) if self.frustum_cull else None
            )
            with hidden_geoms(rc.model, cull, rc.vopt.geomgroup):
                mujoco.mjv_updateScene(
                    rc.model._model, rc.data._data, rc.vopt, rc.pert, rc.cam, mujoco.mjtCatBit.mjCAT_ALL, rc.scn
                )
            mujoco.mjr_render(viewport, rc.scn, rc.con)
            img = np.empty((size, size, 3), dtype=np.uint8)
            mujoco.mjr_readPixels(rgb=img, depth=None, viewport=viewport, con=rc.con)
            out[v] = img
        return out

    def render(self, views: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Upright frames (``[::-1, ::-1]`` of :meth:`render_raw`), after the shift's ``transform_obs``.

        The shift's ``transform_obs`` receives each frame under both its view name (``"third"``) and its robosuite
        observation name (``"agentview_image"``), the same array object; whichever key it replaces is taken.
        """
        frames = {k: np.ascontiguousarray(v[::-1, ::-1]) for k, v in self.render_raw(views).items()}
        hook = getattr(self._shift, "transform_obs", None) if self._shift is not None else None
        if hook is None:
            return frames
        obs_keys = {v: f"{self.cameras[v]}_image" for v in frames}
        shown: dict[str, np.ndarray] = dict(frames)
        shown.update({obs_keys[v]: img for v, img in frames.items()})
        out = hook(shown)
        result = {}
        for v, img in frames.items():
            by_obs, by_view = out.get(obs_keys[v], img), out.get(v, img)
            result[v] = np.ascontiguousarray(by_obs if by_obs is not img else by_view)
        return result

    def proprio(self, obs: Mapping[str, Any] | None = None) -> np.ndarray:
        """ee position (3) + ee axis-angle (3) + gripper qpos (2), float32 (docs/INTERFACES.md)."""
        o = self._last_obs if obs is None else obs
        return np.concatenate(
            [o["robot0_eef_pos"], quat_xyzw_to_axis_angle(o["robot0_eef_quat"]), o["robot0_gripper_qpos"]]
        ).astype(np.float32)

    def get_state(self) -> np.ndarray:
        """Flattened MuJoCo state (time, qpos, qvel)."""
        return self.sim.get_state().flatten()

    def set_state(self, state: np.ndarray) -> None:
        """Set a flattened MuJoCo state and recompute kinematics (for replay and rendering stored states)."""
        self.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.sim.forward()

    def close(self) -> None:
        """Free the render context and the sim now (see the stale-frame note in the module docstring)."""
        if self.raw_env is None:
            return
        sim = getattr(self.raw_env, "sim", None)
        if sim is not None:
            free_render_context(sim)
        with contextlib.suppress(Exception):
            self.raw_env.close()
        self.raw_env = None
        import gc

        gc.collect()

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.info.suite!r}, task_id={self.info.task_id}, name={self.info.name!r})"


def _camera_names(model: Any) -> list[str]:
    return [model.camera_id2name(i) for i in range(model.ncam)]


def make_env(
    suite: str,
    task_id: int,
    *,
    image_size: int = 128,
    cameras: Mapping[str, str] | None = None,
    fast_render: bool = True,
    wait_steps: int = NUM_WAIT_STEPS,
    render: bool = True,
    hard_reset: bool = False,
    mesh_detail: int | str | None = None,
) -> SimEnv:
    """Build the adapter for a task of a LIBERO suite or of a suite added with :func:`register_suite`.

    A LIBERO task takes 3.5-6 s to build (~13 s with a cold file cache).

    Args:
        suite: ``libero_spatial``, ``libero_object``, ``libero_goal``, ``libero_10``, ``libero_90`` or a registered
            suite (built by its factory).
        task_id: task index in the suite.
        image_size: rendered frame size.
        cameras: view -> camera (default third=agentview, wrist=robot0_eye_in_hand).
        fast_render: MSAA and reflections off.
        wait_steps: no-op steps after each reset.
        render: False builds no render context at all (expert rollouts, state-only replay).
        hard_reset: rebuild the env at every reset like LIBERO's default (see :class:`SimEnv`).
        mesh_detail: ``"full"`` (default) or a face budget per visual mesh (see :class:`SimEnv`).

    Raises:
        ValueError: unknown suite or task id, ``hard_reset`` not a bool, a bad ``mesh_detail``.
        ModuleNotFoundError: the ``sim`` extra is not installed.
    """
    hard_reset = _check_flag(hard_reset, "hard_reset")
    parse_mesh_detail(mesh_detail)  # fail before building anything
    # what the frames look like, given to a registered suite's factory and to the LIBERO adapter alike
    frames = {"image_size": image_size, "cameras": cameras, "fast_render": fast_render, "wait_steps": wait_steps}
    factory = suite_factory(suite, task_id) if isinstance(suite, str) else None
    if factory is not None:
        env = factory(int(task_id), render=render, **frames)
        env.hard_reset = hard_reset  # SimEnv rebuilds through its own build callable: no factory support needed
        env.mesh_detail = mesh_detail  # reduced in place (and re-uploaded): no factory support needed either
        return env
    if not isinstance(suite, str) or not suite.startswith("libero"):
        raise ValueError(
            f"suite: expected a LIBERO suite {ALL_LIBERO_SUITES} or a registered one {registered_suites()}, got {suite!r}"
        )
    info = libero_task_info(suite, task_id)
    init_states = libero_init_states(suite, task_id)

    def build() -> Any:
        return build_libero_env(info.bddl_file, image_size, render)

    return SimEnv(build, info, init_states=init_states, hard_reset=hard_reset, mesh_detail=mesh_detail, **frames)


def build_libero_env(bddl_file: str, image_size: int, render: bool, robots: Sequence[str] = ("Panda",)) -> Any:
    """LIBERO's env of one BDDL file, as :class:`SimEnv` builds it (its ``build`` callable; also the official
    LIBERO-Plus variants'): no camera observables, no renderer yet (attached after construction, with MSAA already
    set), soft resets, no episode end of robosuite's own."""
    require_libero()
    from libero.libero.envs.env_wrapper import ControlEnv

    wrapper = ControlEnv(
        bddl_file_name=str(bddl_file),
        robots=list(robots),
        use_camera_obs=False,
        has_renderer=False,
        has_offscreen_renderer=False,
        camera_heights=image_size,
        camera_widths=image_size,
        hard_reset=False,
        ignore_done=True,
        horizon=100_000,
    )
    wrapper.env._vrob_deferred_renderer = bool(render)
    return wrapper.env
