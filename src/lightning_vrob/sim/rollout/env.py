"""The per-worker ``gymnasium.Env``: one :class:`EpisodeSpec` per ``reset``, one action chunk per ``step``."""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob.conditions import is_shift
from lightning_vrob.sim.rollout.records import EpisodeSpec

DEFAULT_ACTION_HORIZON = 8

RESET_MODES: tuple[str, str] = ("soft", "hard")
"""``soft``: the simulator is reused and its state set (fast); ``hard``: the MuJoCo model is rebuilt per reset."""


def _make_shift(spec: EpisodeSpec) -> Any:
    if spec.variant is not None and "_noise_" in spec.variant:  # an official noise task: its own corruption
        from lightning_vrob.sim.liberoplus import liberoplus_axis
        from lightning_vrob.sim.liberoplus_env import LiberoPlusNoise, liberoplus_task

        if liberoplus_axis(spec.variant) == "noise":
            return LiberoPlusNoise(liberoplus_task(spec.suite, spec.variant).params["noise"], spec.seed)
    if not is_shift(spec.condition):
        return None
    from lightning_vrob.sim import shifts

    return shifts.make_shift(spec.condition, spec.severity, spec.seed)


def reset_env_kwargs(reset: str | None) -> dict[str, Any]:
    """The keyword arguments that ask :func:`lightning_vrob.sim.envs.make_env` for a reset mode.

    None asks nothing (the builder's default applies).

    Raises:
        ValueError: ``reset`` is not None, ``"soft"`` or ``"hard"``, or the installed ``make_env`` has no
            ``hard_reset`` option.
    """
    if reset is None:
        return {}
    if reset not in RESET_MODES:
        raise ValueError(f"reset: expected None, 'soft' or 'hard', got {reset!r}")
    from lightning_vrob.sim.envs import make_env

    if "hard_reset" not in inspect.signature(make_env).parameters:
        raise ValueError(f"reset: {reset!r} needs make_env(..., hard_reset=...), which this version lacks")
    return {"hard_reset": reset == "hard"}


TIMING_PARTS = ("build", "reset", "physics", "render")
"""Where a worker's time goes, per episode: env builds, resets (init state, shift, wait steps), control steps,
frames."""


try:  # gymnasium comes with the ``sim`` extra (LIBERO depends on it)
    from gymnasium import Env as _EnvBase
except ModuleNotFoundError:  # pragma: no cover - without the sim extra nothing here can run anyway
    _EnvBase = object  # type: ignore[assignment,misc]


class ChunkedEpisodeEnv(_EnvBase):  # type: ignore[misc]
    """``gymnasium.Env`` running one :class:`EpisodeSpec` per ``reset`` and one action chunk per ``step``.

    Observations are ``{"third": (H,W,3) uint8, "wrist": (H,W,3) uint8, "proprio": (8,) float32}`` rendered
    only at the end of each chunk. ``reset(options={"spec": EpisodeSpec, "video": bool})`` reuses the
    simulator when the task is unchanged. ``step(chunk)`` takes (k, 7) actions (k >= 1) and returns
    ``reward`` 1.0 on success, ``terminated`` on success, ``truncated`` at the step limit, and ``info`` with
    ``success``, ``steps``, ``instruction`` (and ``frames`` of every step for video episodes).

    Args:
        image_size: frame size.
        action_horizon: length of the action space's chunk (the runner's open-loop horizon).
        max_steps: step limit override (default: the suite's).
        reset: ``"soft"`` or ``"hard"`` simulator resets (see :data:`RESET_MODES`); None: the env builder's
            default.
        mesh_detail: ``"full"`` or a face budget per visual mesh (``make_env(..., mesh_detail=...)``); None: the
            builder's default (full).
        instruction_source: ``"bddl"`` (the env's own instruction) or ``"task_language"`` (LIBERO's
            ``task.language`` for LIBERO suites' tasks; see :mod:`lightning_vrob.sim.instructions`).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        image_size: int = 128,
        action_horizon: int = DEFAULT_ACTION_HORIZON,
        max_steps: int | None = None,
        reset: str | None = None,
        mesh_detail: int | str | None = None,
        instruction_source: str = "bddl",
    ) -> None:
        from lightning_vrob._optional import require
        from lightning_vrob.sim.instructions import check_instruction_source

        self.instruction_source = check_instruction_source(instruction_source, auto=False)
        spaces = require("gymnasium.spaces", "sim", "the rollout env")
        if not is_int(action_horizon, 1):
            raise ValueError(f"action_horizon: expected an int >= 1, got {action_horizon!r}")
        self.image_size = int(image_size)
        self.action_horizon = action_horizon
        self.max_steps_override = max_steps
        self.reset_mode = reset
        self._build_kwargs = reset_env_kwargs(reset)
        if mesh_detail is not None:
            from lightning_vrob.sim._lod import parse_mesh_detail

            self._build_kwargs["mesh_detail"] = parse_mesh_detail(mesh_detail)
        img = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {"third": img, "wrist": img, "proprio": spaces.Box(-np.inf, np.inf, (8,), np.float32)}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (action_horizon, 7), np.float32)
        self.sim_env: Any = None
        self._env_key: tuple[str, int, str | None] | None = None
        self.spec_: EpisodeSpec | None = None
        self._shift: Any = None
        self._video = False
        self._frames: list[np.ndarray] = []
        self._limit = 0
        self._obs: dict[str, np.ndarray] | None = None
        self.sim_seconds = 0.0  # time spent in physics + rendering (for the benchmark's overhead ratio)
        self.timing = dict.fromkeys(TIMING_PARTS, 0.0)  # this episode's seconds per part (RolloutStats sums them)

    def _env_for(self, spec: EpisodeSpec) -> Any:
        from lightning_vrob.sim.envs import make_env

        cur = self.sim_env
        if cur is not None and self._env_key == (spec.suite, spec.task_id, spec.variant):
            return cur
        t0 = time.perf_counter()
        if cur is not None:  # close (and collect) the old env before the next one: no stale EGL frames
            cur.close()
            self.sim_env = None
        if spec.variant is not None:  # an official LIBERO-Plus task, built as the benchmark builds it
            from lightning_vrob.sim.liberoplus_env import liberoplus_task, make_liberoplus_env

            task = liberoplus_task(spec.suite, spec.variant)
            self.sim_env = make_liberoplus_env(task, image_size=self.image_size, **self._build_kwargs)
        else:
            self.sim_env = make_env(spec.suite, spec.task_id, image_size=self.image_size, **self._build_kwargs)
        info = self.sim_env.info
        if self.instruction_source != "bddl" and info.bddl_file and spec.suite.startswith("libero"):
            from lightning_vrob.sim.instructions import task_instruction

            text = task_instruction(info.name, info.instruction, self.instruction_source)
            self.sim_env.info = dataclasses.replace(info, instruction=text)  # reset() starts from info.instruction
        self._env_key = (spec.suite, spec.task_id, spec.variant)
        self.timing["build"] += time.perf_counter() - t0
        return self.sim_env

    def _observe(self, frames: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        env = self.sim_env
        if frames is None:
            t0 = time.perf_counter()
            frames = env.render(("third", "wrist"))
            self.timing["render"] += time.perf_counter() - t0
        return {"third": frames["third"], "wrist": frames["wrist"], "proprio": env.proprio()}

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[dict, dict]:
        opts = dict(options or {})
        spec = opts.get("spec")
        if not isinstance(spec, EpisodeSpec):
            raise ValueError(f"options['spec']: expected an EpisodeSpec, got {type(spec).__name__}")
        self.timing = dict.fromkeys(TIMING_PARTS, 0.0)
        env = self._env_for(spec)
        self.spec_ = spec
        self._shift = _make_shift(spec)
        self._video = bool(opts.get("video", False))
        t0 = time.perf_counter()
        seed = spec.seed if seed is None else int(seed)
        if spec.start == "fresh":  # LIBERO's own placement initializer, seeded by the spec's init_state
            env.reset(None, seed=seed, placement_seed=spec.init_state, shift=self._shift)
        else:
            env.reset(spec.init_state, seed=seed, shift=self._shift)
        self.timing["reset"] += time.perf_counter() - t0
        self._limit = env.max_steps if self.max_steps_override is None else int(self.max_steps_override)
        self._obs = self._observe()
        self.sim_seconds = time.perf_counter() - t0
        self._frames = [self._video_frame(self._obs)] if self._video else []
        return self._obs, {"instruction": env.instruction, "steps": 0, "success": False}

    @staticmethod
    def _video_frame(obs: Mapping[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs["third"], obs["wrist"]], axis=1)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        env = self.sim_env
        if env is None or self.spec_ is None:
            raise RuntimeError("step: call reset(options={'spec': ...}) first")
        chunk = np.asarray(action, dtype=np.float64)
        if chunk.ndim == 1:
            chunk = chunk[None]
        if chunk.ndim != 2 or chunk.shape[1] != 7 or len(chunk) < 1:
            raise ValueError(f"action: expected a chunk (k, 7) with k >= 1, got shape {chunk.shape}")
        t0 = time.perf_counter()
        success = env.succeeded
        for a in chunk[: self.action_horizon]:
            if success or env.steps >= self._limit:
                break
            t_step = time.perf_counter()
            _, ok = env.step(np.clip(a, -1.0, 1.0))
            self.timing["physics"] += time.perf_counter() - t_step
            success = success or ok
            if self._video:
                self._frames.append(self._video_frame(self._observe()))
        terminated = bool(success)
        truncated = not terminated and env.steps >= self._limit
        if not (terminated or truncated):
            self._obs = self._observe() if not self._video else self._observe_from_video()
        self.sim_seconds += time.perf_counter() - t0
        info = {"success": terminated, "steps": env.steps, "instruction": env.instruction}
        if (terminated or truncated) and self._video:
            info["frames"] = self._frames
        return self._obs, float(terminated), terminated, truncated, info

    def _observe_from_video(self) -> dict[str, np.ndarray]:
        # the last video frame is the current observation: split it instead of rendering twice
        frame = self._frames[-1]
        w = frame.shape[1] // 2
        return {"third": frame[:, :w], "wrist": frame[:, w:], "proprio": self.sim_env.proprio()}

    def shift_description(self) -> dict[str, Any] | None:
        describe = getattr(self._shift, "describe", None)
        return None if describe is None else describe()

    def close(self) -> None:
        if self.sim_env is not None:
            self.sim_env.close()
            self.sim_env, self._env_key = None, None
