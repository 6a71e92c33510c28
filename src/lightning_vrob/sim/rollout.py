"""Closed-loop rollouts: many episodes in subprocess env workers, one batched policy call per chunk.

:func:`run_episodes` runs a list of :class:`EpisodeSpec` with ``num_workers`` processes, each holding one
:class:`ChunkedEpisodeEnv` (a ``gymnasium.Env`` over :class:`~lightning_vrob.sim.envs.SimEnv`):

- the policy is called in the main process, batched over every worker that waits for actions, with the batch
  contract's observation (``views`` float (B,3,H,W) in [0,1] keys ``third``/``wrist``, ``instruction``,
  ``proprio`` (B,8)); view interventions (``blackout_*``, ``blur_*``) are applied to the policy's views here;
- a worker executes ``action_horizon`` (8) actions of the returned chunk open-loop and renders only at the end of
  the chunk, where the policy looks next (plus every step of the episodes chosen for video);
- workers are paced independently: a worker building an env for a new task (3-6 s) does not hold the others;
  episodes of one task go to the worker that already has its env;
- observations travel through gymnasium shared memory (no pickling of frames);
- each finished episode is appended to ``results_path`` as one JSON line (flush + fsync); a rerun skips the
  episodes already there (a torn last line from a killed run is ignored);
- a worker that raises or dies (segfault, ``os.kill``, out of memory) or stops answering marks its episode failed
  with the reason, is restarted, and the run goes on;
- results depend only on the spec and the policy: the env side is seeded per episode and a reused env starts
  every episode exactly like a fresh one, so a deterministic policy gives the same results for any
  ``num_workers`` (randomness inside the policy is the policy's business);
- workers start from a ``forkserver`` that has imported the simulator stack once (a restart takes ~0.1 s plus
  the env build); with ``context="spawn"`` a script that calls :func:`run_episodes` needs the usual
  ``if __name__ == "__main__":`` guard.

What gymnasium provides and what is written here: the per-worker env is a plain ``gymnasium.Env``
(spaces, ``reset(seed, options)``, ``step``), so it also runs under ``gymnasium.vector.SyncVectorEnv`` /
``AsyncVectorEnv``; the observation buffers are ``gymnasium.vector.utils`` shared memory. ``AsyncVectorEnv``
itself is not used because it steps all envs in lock-step (one slow reset stalls every worker), gives every
sub-env the same reset options, builds a throw-away env in the parent process, and shuts a worker down on its
first error with no way to restart it; the scheduler, the restart logic, the per-episode specs and the JSONL log
are written here.

Example::

    from lightning_vrob.sim.rollout import EpisodeSpec, run_episodes

    specs = [EpisodeSpec("libero_object", t, k) for t in range(10) for k in range(5)]
    results = run_episodes(policy, specs, num_workers=2, results_path="eval/results.jsonl")
    print(sum(r.success for r in results) / len(results))
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np

SHIFT_CONDITIONS: tuple[str, ...] = ("camera", "robot", "language", "light", "background", "noise", "layout")
"""Env-shift conditions (implemented by :mod:`lightning_vrob.sim.shifts`)."""

DEFAULT_ACTION_HORIZON = 8


# ------------------------------------------------------------------------------------------------ specs / results
def is_view_intervention(condition: str) -> bool:
    """Whether ``condition`` is applied to the policy's views (``blackout_*``, ``blur_*``)."""
    return isinstance(condition, str) and (condition.startswith("blackout_") or condition.startswith("blur_"))


def validate_condition(condition: str) -> str:
    """Return ``condition`` if it is ``clean``, an env shift or a view intervention.

    Raises:
        ValueError: naming the condition and the valid ones.
    """
    if condition == "clean" or condition in SHIFT_CONDITIONS:
        return condition
    if is_view_intervention(condition):
        from lightning_vrob.views import parse_intervention

        parse_intervention(condition)
        return condition
    raise ValueError(
        f"condition: expected 'clean', an env shift {list(SHIFT_CONDITIONS)} or a view intervention "
        f"('blackout_third', 'blackout_wrist', 'blur_third_<s>', 'blur_wrist_<s>'), got {condition!r}"
    )


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode.

    Attributes:
        suite: suite name (``libero_object``, ... or one added with ``sim.envs.register_suite``).
        task_id: task index in the suite.
        init_state: index of the task's fixed init state.
        condition: ``clean``, an env shift (``camera``, ``robot``, ``language``, ``light``, ``background``,
            ``noise``, ``layout``) or a view intervention (``blackout_third``, ``blur_wrist_6``, ...).
        seed: seeds the env reset and the shift.
        severity: shift severity 1..5 (None: drawn per episode by the shift); ignored for other conditions.
    """

    suite: str
    task_id: int
    init_state: int
    condition: str = "clean"
    seed: int = 0
    severity: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.suite, str) or not self.suite:
            raise ValueError(f"suite: expected a non-empty str, got {self.suite!r}")
        for name in ("task_id", "init_state", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name}: expected an int >= 0, got {v!r}")
        if self.severity is not None and (
            isinstance(self.severity, bool)
            or not isinstance(self.severity, (int, np.integer))
            or not 1 <= self.severity <= 5
        ):
            raise ValueError(f"severity: expected None or an int in 1..5, got {self.severity!r}")
        validate_condition(self.condition)

    @property
    def key(self) -> str:
        """Unique id used to skip finished episodes on a rerun."""
        sev = "-" if self.severity is None else str(self.severity)
        return f"{self.suite}/{self.task_id}/{self.init_state}/{self.condition}/{sev}/{self.seed}"


@dataclass
class EpisodeResult:
    """The outcome of one episode (one JSON line in the results file).

    Attributes:
        suite, task_id, init_state, condition, seed, severity: the :class:`EpisodeSpec` fields.
        success: the env's success check passed within the step limit.
        steps: policy steps executed (wait steps not counted).
        wall_s: seconds from the worker's reset to the end of the episode.
        error: why the episode failed without an outcome ("" when it ran to the end).
        instruction: the instruction the policy got (after a language shift).
        video_path: MP4 of the episode ("" when none was recorded).
        worker: index of the worker that ran it.
        shift: parameters the env shift applied (``Shift.describe()``), or None.
    """

    suite: str
    task_id: int
    init_state: int
    condition: str
    seed: int
    severity: int | None
    success: bool
    steps: int
    wall_s: float
    error: str = ""
    instruction: str = ""
    video_path: str = ""
    worker: int = -1
    shift: dict[str, Any] | None = None

    @property
    def spec(self) -> EpisodeSpec:
        return EpisodeSpec(self.suite, self.task_id, self.init_state, self.condition, self.seed, self.severity)

    @property
    def key(self) -> str:
        return self.spec.key

    @classmethod
    def failed(
        cls, spec: EpisodeSpec, error: str, *, steps: int = 0, wall_s: float = 0.0, worker: int = -1
    ) -> EpisodeResult:
        return cls(
            spec.suite, spec.task_id, spec.init_state, spec.condition, spec.seed, spec.severity,
            success=False, steps=steps, wall_s=wall_s, error=error, worker=worker,
        )  # fmt: skip

    def to_json(self) -> str:
        return json.dumps(asdict(self), default=_json_default)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeResult:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def load_results(path: str | os.PathLike) -> list[EpisodeResult]:
    """Read a results JSONL file; malformed lines (a torn last line after a kill) are skipped."""
    p = Path(path)
    if not p.exists():
        return []
    out = []
    with open(p, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(EpisodeResult.from_dict(json.loads(line)))
            except (json.JSONDecodeError, TypeError):
                continue
    return out


class _ResultsLog:
    """Append-only JSONL with one fsynced line per episode; repairs a torn last line before appending."""

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = None if path is None else Path(path)
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb+") as fh:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":  # torn last line: terminate it so the next record starts cleanly
                    fh.write(b"\n")
                    fh.flush()
                    os.fsync(fh.fileno())

    def append(self, result: EpisodeResult) -> None:
        if self.path is None:
            return
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(result.to_json() + "\n")
            fh.flush()
            os.fsync(fh.fileno())


@dataclass(frozen=True)
class RolloutContext:
    """What the runner tells a policy about each row of a batch (see ``set_rollout_context``).

    Attributes:
        spec: the episode.
        step: policy steps already executed in the episode (0 at the first call).
        worker: worker index.
        worker_pid: the worker's process id.
    """

    spec: EpisodeSpec
    step: int
    worker: int
    worker_pid: int


# ------------------------------------------------------------------------------------------------ gymnasium env
def _make_shift(spec: EpisodeSpec) -> Any:
    if spec.condition not in SHIFT_CONDITIONS:
        return None
    try:
        from lightning_vrob.sim import shifts
    except ModuleNotFoundError as err:
        if err.name and err.name.endswith("shifts"):
            raise ModuleNotFoundError(
                f"condition {spec.condition!r} needs lightning_vrob.sim.shifts (make_shift), which is not installed"
            ) from err
        raise
    return shifts.make_shift(spec.condition, spec.severity, spec.seed)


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
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self, image_size: int = 128, action_horizon: int = DEFAULT_ACTION_HORIZON, max_steps: int | None = None
    ) -> None:
        from lightning_vrob._optional import require

        spaces = require("gymnasium.spaces", "sim", "the rollout env")
        if isinstance(action_horizon, bool) or not isinstance(action_horizon, int) or action_horizon < 1:
            raise ValueError(f"action_horizon: expected an int >= 1, got {action_horizon!r}")
        self.image_size = int(image_size)
        self.action_horizon = action_horizon
        self.max_steps_override = max_steps
        img = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {"third": img, "wrist": img, "proprio": spaces.Box(-np.inf, np.inf, (8,), np.float32)}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (action_horizon, 7), np.float32)
        self.sim_env: Any = None
        self._env_key: tuple[str, int] | None = None
        self.spec_: EpisodeSpec | None = None
        self._shift: Any = None
        self._video = False
        self._frames: list[np.ndarray] = []
        self._limit = 0
        self._obs: dict[str, np.ndarray] | None = None
        self.sim_seconds = 0.0  # time spent in physics + rendering (for the benchmark's overhead ratio)

    def _env_for(self, spec: EpisodeSpec) -> Any:
        from lightning_vrob.sim.envs import make_env

        cur = self.sim_env
        if cur is not None and self._env_key == (spec.suite, spec.task_id):
            return cur
        if cur is not None:  # close (and collect) the old env before the next one: no stale EGL frames
            cur.close()
            self.sim_env = None
        self.sim_env = make_env(spec.suite, spec.task_id, image_size=self.image_size)
        self._env_key = (spec.suite, spec.task_id)
        return self.sim_env

    def _observe(self, frames: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        env = self.sim_env
        if frames is None:
            frames = env.render(("third", "wrist"))
        return {"third": frames["third"], "wrist": frames["wrist"], "proprio": env.proprio()}

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[dict, dict]:
        opts = dict(options or {})
        spec = opts.get("spec")
        if not isinstance(spec, EpisodeSpec):
            raise ValueError(f"options['spec']: expected an EpisodeSpec, got {type(spec).__name__}")
        env = self._env_for(spec)
        self.spec_ = spec
        self._shift = _make_shift(spec)
        self._video = bool(opts.get("video", False))
        t0 = time.perf_counter()
        env.reset(spec.init_state, seed=spec.seed if seed is None else int(seed), shift=self._shift)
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
            _, ok = env.step(np.clip(a, -1.0, 1.0))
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


# ------------------------------------------------------------------------------------------------ worker process
def _write_video(path: str, frames: Sequence[np.ndarray], fps: int) -> str:
    import imageio.v2 as imageio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.tmp.mp4"
    with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
        for f in frames:
            w.append_data(np.ascontiguousarray(f))
    os.replace(tmp, path)
    return path


def _worker_main(
    index: int,
    conn: Connection,
    shm: Any,
    env_kwargs: dict[str, Any],
    video_fps: int,
    env_vars: dict[str, str],
) -> None:
    """Subprocess loop: ('begin', spec, video_path) -> obs; ('act', chunk) -> obs | done; ('close',)."""
    os.environ.update(env_vars)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and closes us
    from gymnasium.vector.utils import write_to_shared_memory

    env = ChunkedEpisodeEnv(**env_kwargs)
    video_path = ""
    t_start = 0.0
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            cmd = msg[0]
            try:
                if cmd == "begin":
                    spec, video_path = msg[1], msg[2]
                    t_start = time.perf_counter()
                    obs, info = env.reset(options={"spec": spec, "video": bool(video_path)})
                    write_to_shared_memory(env.observation_space, index, obs, shm)
                    conn.send(("obs", info["instruction"], 0, env.sim_seconds))
                elif cmd == "act":
                    obs, _, terminated, truncated, info = env.step(msg[1])
                    if terminated or truncated:
                        path = ""
                        if video_path and "frames" in info:
                            path = _write_video(video_path, info["frames"], video_fps)
                        conn.send(
                            ("done", bool(terminated), int(info["steps"]), time.perf_counter() - t_start, path,
                             info["instruction"], env.shift_description(), env.sim_seconds)
                        )  # fmt: skip
                    else:
                        write_to_shared_memory(env.observation_space, index, obs, shm)
                        conn.send(("obs", info["instruction"], int(info["steps"]), env.sim_seconds))
                elif cmd == "close":
                    break
                else:
                    raise RuntimeError(f"unknown command {cmd!r}")
            except Exception as err:  # noqa: BLE001 - reported to the parent, which restarts this worker
                conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=6)}"))
                break
    finally:
        with contextlib.suppress(Exception):
            env.close()
        with contextlib.suppress(Exception):
            conn.close()


@dataclass
class _Worker:
    index: int
    process: Any
    conn: Connection
    task: tuple[str, int] | None = None
    spec: EpisodeSpec | None = None
    state: str = "idle"  # idle | resetting | waiting | stepping
    steps: int = 0
    instruction: str = ""
    since: float = 0.0
    started: float = 0.0
    sim_seconds: float = 0.0


@dataclass
class RolloutStats:
    """Run-level counters (filled by :func:`run_episodes` when passed as ``stats``).

    Attributes:
        episodes: episodes run in this call (not the ones skipped as already done).
        policy_calls: batched policy calls.
        policy_rows: rows over all policy calls (mean batch = policy_rows / policy_calls).
        policy_seconds: time inside the policy.
        sim_seconds: time the workers spent in physics + rendering (sum over workers).
        restarts: worker restarts after errors, crashes or timeouts.
        wall_s: wall time of the call.
    """

    episodes: int = 0
    policy_calls: int = 0
    policy_rows: int = 0
    policy_seconds: float = 0.0
    sim_seconds: float = 0.0
    restarts: int = 0
    wall_s: float = 0.0


class _Pool:
    """The subprocess workers, with restart on error or death."""

    def __init__(self, n: int, env_kwargs: dict[str, Any], video_fps: int, context: str) -> None:
        from lightning_vrob._optional import require

        vec_utils = require("gymnasium.vector.utils", "sim", "the rollout workers' shared memory")
        create_shared_memory, read_from_shared_memory = (
            vec_utils.create_shared_memory,
            vec_utils.read_from_shared_memory,
        )

        if context == "forkserver":
            # workers fork from a server that has imported the simulator stack once: a (re)started worker is up in
            # ~0.1 s instead of re-importing torch, robosuite and LIBERO (~4 s); no GL context exists in the server
            self.ctx = mp.get_context("forkserver")
            self.ctx.set_forkserver_preload(
                ["lightning_vrob.sim.rollout", "lightning_vrob.sim.envs", "libero.libero.envs"]
            )
        else:
            self.ctx = mp.get_context(context)
        self.env_kwargs = env_kwargs
        self.video_fps = video_fps
        space = ChunkedEpisodeEnv(**env_kwargs).observation_space
        self.shm = create_shared_memory(space, n=n, ctx=self.ctx)
        self.obs = read_from_shared_memory(space, self.shm, n=n)
        self.env_vars = {
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
            "MKL_NUM_THREADS": os.environ.get("MKL_NUM_THREADS", "1"),
        }
        for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS", "MUJOCO_EGL_DEVICE_ID"):
            if k in os.environ:
                self.env_vars[k] = os.environ[k]
        self.workers = [self._spawn(i) for i in range(n)]

    def _spawn(self, index: int) -> _Worker:
        parent, child = self.ctx.Pipe()
        p = self.ctx.Process(
            target=_worker_main,
            args=(index, child, self.shm, self.env_kwargs, self.video_fps, self.env_vars),
            name=f"vrob-rollout-{index}",
            daemon=True,
        )
        p.start()
        child.close()
        return _Worker(index, p, parent)

    def restart(self, w: _Worker) -> _Worker:
        self._stop(w, graceful=False)
        new = self._spawn(w.index)
        self.workers[w.index] = new
        return new

    @staticmethod
    def _stop(w: _Worker, graceful: bool) -> None:
        if graceful and w.process.is_alive():
            with contextlib.suppress(Exception):
                w.conn.send(("close",))
            w.process.join(timeout=10)
        if w.process.is_alive():
            w.process.kill()
        w.process.join(timeout=10)
        with contextlib.suppress(Exception):
            w.conn.close()

    def close(self) -> None:
        for w in self.workers:
            self._stop(w, graceful=True)


def _order_for_reuse(specs: Sequence[EpisodeSpec]) -> list[int]:
    """Indices of ``specs`` grouped by task (then condition) so each worker builds few envs."""
    return sorted(range(len(specs)), key=lambda i: (specs[i].suite, specs[i].task_id, specs[i].condition, i))


def _pick(queue_: deque[int], specs: Sequence[EpisodeSpec], w: _Worker, busy_tasks: set[tuple[str, int]]) -> int | None:
    if not queue_:
        return None
    if w.task is not None:  # same task as this worker's env
        for j, i in enumerate(queue_):
            if (specs[i].suite, specs[i].task_id) == w.task:
                del queue_[j]
                return i
    for j, i in enumerate(queue_):  # a task no other worker is on
        if (specs[i].suite, specs[i].task_id) not in busy_tasks:
            del queue_[j]
            return i
    return queue_.popleft()


def _to_views(obs: Mapping[str, np.ndarray], rows: Sequence[int], device: Any) -> tuple[dict[str, Any], Any]:
    import torch

    idx = np.asarray(rows)
    views = {
        v: torch.from_numpy(np.ascontiguousarray(obs[v][idx])).to(device).permute(0, 3, 1, 2).float().div_(255.0)
        for v in ("third", "wrist")
    }
    proprio = torch.from_numpy(np.ascontiguousarray(obs["proprio"][idx])).to(device).float()
    return views, proprio


def _apply_interventions(views: dict[str, Any], conditions: Sequence[str]) -> dict[str, Any]:
    if not any(is_view_intervention(c) for c in conditions):
        return views
    import torch

    from lightning_vrob.views import apply_intervention

    out = {k: v.clone() for k, v in views.items()}
    for cond in sorted(set(conditions)):
        if not is_view_intervention(cond):
            continue
        sel = torch.tensor([i for i, c in enumerate(conditions) if c == cond], device=views["third"].device)
        sub = apply_intervention({k: v[sel] for k, v in views.items()}, cond)
        for k in out:
            out[k][sel] = sub[k]
    return out


def _policy_device(policy: Any, device: Any) -> Any:
    import torch

    if device is not None:
        return torch.device(device)
    params = getattr(policy, "parameters", None)
    if callable(params):
        with contextlib.suppress(StopIteration, TypeError):
            return next(iter(params())).device
    return torch.device("cpu")


def _call_policy(policy: Any, views: dict[str, Any], instructions: list[str], proprio: Any, batch: int) -> np.ndarray:
    import torch

    with torch.no_grad():
        out = policy.predict_action_chunk(views, instructions, proprio)
    # float64 end to end: a float32 round trip would perturb replayed action sequences
    arr = out.detach().cpu().double().numpy() if isinstance(out, torch.Tensor) else np.asarray(out, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[:, None, :]
    if arr.ndim != 3 or arr.shape[0] != batch or arr.shape[2] != 7 or arr.shape[1] < 1:
        raise ValueError(f"policy.predict_action_chunk: expected (B={batch}, T, 7) env-space actions, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("policy.predict_action_chunk: returned NaN/inf actions")
    return arr


def run_episodes(
    policy: Any,
    specs: Iterable[EpisodeSpec],
    *,
    num_workers: int = 2,
    results_path: str | os.PathLike | None = None,
    image_size: int = 128,
    action_horizon: int = DEFAULT_ACTION_HORIZON,
    max_steps: int | None = None,
    video_episodes: int = 0,
    video_dir: str | os.PathLike | None = None,
    video_fps: int = 20,
    device: Any = None,
    worker_timeout_s: float = 900.0,
    batch_wait_s: float | None = None,
    retry_errors: bool = False,
    show_progress: bool = False,
    on_result: Callable[[EpisodeResult], None] | None = None,
    stats: RolloutStats | None = None,
    context: str | None = None,
) -> list[EpisodeResult]:
    """Run episodes in subprocess workers with batched policy calls; see the module docstring.

    Args:
        policy: object with ``predict_action_chunk(views, instruction, proprio) -> (B, T, 7)`` env-space actions
            (Tensor or array). If it has ``set_rollout_context(contexts)``, that is called before every batch
            with one :class:`RolloutContext` per row.
        specs: the episodes (duplicates by key are run once).
        num_workers: env processes (one env each).
        results_path: JSONL file of results; episodes already in it are skipped and returned as they are.
        image_size: frame size the policy sees.
        action_horizon: actions executed open-loop per policy call (the first ones of each chunk).
        max_steps: step limit override (default per suite: 220/280/300/520).
        video_episodes: record the first K episodes (in ``specs`` order) of each condition.
        video_dir: where the MP4s go (default ``<results_path dir>/videos``).
        video_fps: frames per second of the videos.
        device: device for the policy's inputs (default: the policy's parameters' device, else CPU).
        worker_timeout_s: a worker silent this long on one command is killed; its episode fails.
        batch_wait_s: longest a worker waiting for actions waits for other workers to join its policy batch;
            None adapts it to the measured duration of one policy call (0 never waits, ``inf`` always batches
            every worker that is not resetting).
        show_progress: tqdm bar with the running success rate.
        retry_errors: on a rerun, run again the episodes recorded with an ``error`` (crash, timeout, exception)
            instead of returning their failed result; the new result is appended (the last line per key wins).
        on_result: called with each new result (in completion order).
        stats: filled with run counters.
        context: multiprocessing start method: None picks ``forkserver`` (with the simulator modules preloaded)
            where available, else ``spawn``. ``fork`` is refused: a forked GL/OpenMP state is not safe.

    Returns:
        One :class:`EpisodeResult` per unique spec, in ``specs`` order.

    Raises:
        ValueError: an argument out of range, or the policy returns a wrongly shaped chunk.
        TypeError: ``policy`` lacks ``predict_action_chunk`` or a spec is not an :class:`EpisodeSpec`.
    """
    t_run = time.perf_counter()
    if not callable(getattr(policy, "predict_action_chunk", None)):
        raise TypeError(
            "policy: expected an object with predict_action_chunk(views, instruction, proprio), "
            f"got {type(policy).__name__}"
        )
    specs_list: list[EpisodeSpec] = []
    seen: set[str] = set()
    for s in specs:
        if not isinstance(s, EpisodeSpec):
            raise TypeError(f"specs: expected EpisodeSpec items, got {type(s).__name__}")
        if s.key not in seen:
            seen.add(s.key)
            specs_list.append(s)
    for name, v, lo in (
        ("num_workers", num_workers, 1),
        ("action_horizon", action_horizon, 1),
        ("video_episodes", video_episodes, 0),
        ("image_size", image_size, 8),
    ):  # noqa: E501
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps: expected None or an int >= 1, got {max_steps!r}")
    if batch_wait_s is not None and not batch_wait_s >= 0:
        raise ValueError(f"batch_wait_s: expected None or a number >= 0, got {batch_wait_s!r}")
    if worker_timeout_s <= 0:
        raise ValueError(f"worker_timeout_s: expected > 0, got {worker_timeout_s!r}")
    stats = stats if stats is not None else RolloutStats()
    if context is None:
        context = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    if context not in ("forkserver", "spawn"):
        raise ValueError(f"context: expected None, 'forkserver' or 'spawn', got {context!r}")

    log = _ResultsLog(results_path)
    done: dict[str, EpisodeResult] = {}
    if results_path is not None:
        for r in load_results(results_path):
            done[r.key] = r  # the last line per key wins
        if retry_errors:
            done = {k: r for k, r in done.items() if not r.error}
    todo = [i for i, s in enumerate(specs_list) if s.key not in done]

    video_keys: set[str] = set()
    if video_episodes:
        per_cond: dict[str, int] = {}
        for s in specs_list:
            if per_cond.get(s.condition, 0) < video_episodes:
                per_cond[s.condition] = per_cond.get(s.condition, 0) + 1
                video_keys.add(s.key)
        if video_dir is None:
            if results_path is None:
                raise ValueError("video_dir: required when video_episodes > 0 and results_path is None")
            video_dir = Path(results_path).parent / "videos"
    results: dict[str, EpisodeResult] = dict(done)
    if not todo:
        stats.wall_s = time.perf_counter() - t_run
        return [results[s.key] for s in specs_list]

    bar = None
    if show_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="rollouts", unit="ep")
    n_ok = 0

    def finish(result: EpisodeResult) -> None:
        nonlocal n_ok
        results[result.key] = result
        log.append(result)
        stats.episodes += 1
        n_ok += int(result.success)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{n_ok / stats.episodes:.2f}")
        if on_result is not None:
            on_result(result)

    dev = _policy_device(policy, device)
    set_ctx = getattr(policy, "set_rollout_context", None)
    ema_policy_s: float | None = None
    env_kwargs = {"image_size": image_size, "action_horizon": action_horizon, "max_steps": max_steps}
    pool = _Pool(min(num_workers, len(todo)), env_kwargs, video_fps, context)
    order = _order_for_reuse([specs_list[i] for i in todo])
    queue_: deque[int] = deque(todo[j] for j in order)

    def video_path_for(spec: EpisodeSpec) -> str:
        if spec.key not in video_keys:
            return ""
        name = spec.key.replace("/", "_")
        return str(Path(video_dir) / f"{name}.mp4")

    def start(w: _Worker) -> None:
        busy = {x.task for x in pool.workers if x.state != "idle" and x.task is not None}
        i = _pick(queue_, specs_list, w, busy)
        if i is None:
            return
        spec = specs_list[i]
        w.spec, w.state, w.steps, w.since, w.started = spec, "resetting", 0, time.perf_counter(), time.perf_counter()
        w.task = (spec.suite, spec.task_id)
        try:
            w.conn.send(("begin", spec, video_path_for(spec)))
        except (BrokenPipeError, OSError) as err:
            fail(w, f"worker {w.index} unreachable: {err}")

    def fail(w: _Worker, why: str) -> None:
        spec = w.spec
        if spec is not None:
            finish(
                EpisodeResult.failed(spec, why, steps=w.steps, wall_s=time.perf_counter() - w.started, worker=w.index)
            )
        stats.restarts += 1
        pool.restart(w)

    try:
        for w in pool.workers:
            start(w)
        while True:
            active = [w for w in pool.workers if w.state != "idle"]
            if not active and not queue_:
                break
            # Batched policy call: when no worker is mid-chunk (workers still resetting never hold the batch), or when
            # the first waiting worker has waited as long as one policy call takes -- waiting for stragglers pays
            # off for an expensive policy, not for a cheap one.
            waiting = [w for w in pool.workers if w.state == "waiting"]
            stepping = any(w.state == "stepping" for w in pool.workers)
            waited = time.perf_counter() - min((w.since for w in waiting), default=time.perf_counter())
            limit = batch_wait_s if batch_wait_s is not None else (math.inf if ema_policy_s is None else ema_policy_s)
            if waiting and (not stepping or waited >= limit):
                rows = [w.index for w in waiting]
                views, proprio = _to_views(pool.obs, rows, dev)
                views = _apply_interventions(views, [w.spec.condition for w in waiting])
                if set_ctx is not None:
                    set_ctx([RolloutContext(w.spec, w.steps, w.index, w.process.pid) for w in waiting])
                t0 = time.perf_counter()
                chunks = _call_policy(policy, views, [w.instruction for w in waiting], proprio, len(waiting))
                dt = time.perf_counter() - t0
                stats.policy_seconds += dt
                ema_policy_s = dt if ema_policy_s is None else 0.8 * ema_policy_s + 0.2 * dt
                stats.policy_calls += 1
                stats.policy_rows += len(waiting)
                for w, chunk in zip(waiting, chunks, strict=True):
                    w.state, w.since = "stepping", time.perf_counter()
                    try:
                        w.conn.send(("act", chunk[:action_horizon].astype(np.float64)))
                    except (BrokenPipeError, OSError):
                        pass  # the death is picked up below
                continue
            busy = [w for w in pool.workers if w.state in ("resetting", "stepping")]
            if not busy:
                for w in pool.workers:
                    if w.state == "idle" and queue_:
                        start(w)
                continue
            timeout = 1.0 if not waiting else max(0.0, min(1.0, limit - waited))
            ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=timeout)
            now = time.perf_counter()
            for w in busy:
                if w.conn in ready:
                    try:
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        code = w.process.exitcode
                        w.process.join(timeout=5)
                        code = w.process.exitcode if code is None else code
                        fail(w, f"worker {w.index} died (exit code {code}) during {w.state}")
                        start(pool.workers[w.index])
                        continue
                    kind = msg[0]
                    if kind == "obs":
                        w.state, w.instruction, w.steps, w.since = "waiting", msg[1], msg[2], time.perf_counter()
                    elif kind == "done":
                        _, success, steps, wall, vpath, instr, shift, sim_s = msg
                        stats.sim_seconds += sim_s
                        spec = w.spec
                        finish(
                            EpisodeResult(
                                spec.suite, spec.task_id, spec.init_state, spec.condition, spec.seed, spec.severity,
                                success=success, steps=steps, wall_s=float(wall), instruction=instr,
                                video_path=vpath, worker=w.index, shift=shift,
                            )
                        )  # fmt: skip
                        w.state, w.spec = "idle", None
                        start(w)
                    elif kind == "error":
                        fail(w, msg[1].strip())
                        start(pool.workers[w.index])
                elif w.process.sentinel in ready or not w.process.is_alive():
                    if w.conn.poll():  # its last message arrives before the EOF: read it next round
                        continue
                    fail(w, f"worker {w.index} died (exit code {w.process.exitcode}) during {w.state}")
                    start(pool.workers[w.index])
                elif now - w.since > worker_timeout_s:
                    fail(w, f"worker {w.index} timed out after {worker_timeout_s:.0f} s during {w.state}")
                    start(pool.workers[w.index])
    finally:
        pool.close()
        if bar is not None:
            bar.close()
        stats.wall_s = time.perf_counter() - t_run
    return [results[s.key] for s in specs_list]


def success_rate(results: Sequence[EpisodeResult], condition: str | None = None) -> float:
    """Fraction of successful episodes (optionally of one condition); nan when there are none."""
    sel = [r for r in results if condition is None or r.condition == condition]
    return float(sum(r.success for r in sel) / len(sel)) if sel else math.nan


def summarize(results: Sequence[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Per-condition ``{"success": rate, "episodes": n, "errors": n}``."""
    out: dict[str, dict[str, float]] = {}
    for cond in sorted({r.condition for r in results}):
        sel = [r for r in results if r.condition == cond]
        out[cond] = {
            "success": success_rate(sel),
            "episodes": float(len(sel)),
            "errors": float(sum(1 for r in sel if r.error)),
        }
    return out


__all__ = [
    "DEFAULT_ACTION_HORIZON",
    "SHIFT_CONDITIONS",
    "ChunkedEpisodeEnv",
    "EpisodeResult",
    "EpisodeSpec",
    "RolloutContext",
    "RolloutStats",
    "is_view_intervention",
    "load_results",
    "run_episodes",
    "success_rate",
    "summarize",
    "validate_condition",
]
