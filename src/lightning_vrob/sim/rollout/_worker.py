"""Env worker processes and the typed messages between them and the scheduler.

The scheduler sends :class:`Begin` (reset to an episode), :class:`Act` (execute a chunk) and :class:`Close`; a
worker answers :class:`Observed` (a new observation is in shared memory), :class:`Finished` (the episode ended)
or :class:`Failed` (an exception; the worker then exits and the scheduler restarts it). A :class:`Begin` may
arrive at any time: it abandons the current episode (the scheduler does that after a policy error).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from lightning_vrob.sim.rollout.env import ChunkedEpisodeEnv
from lightning_vrob.sim.rollout.records import EpisodeSpec


# ------------------------------------------------------------------------------------------------ messages
@dataclass(frozen=True)
class Begin:
    """Reset to ``spec``; record every frame to ``video_path`` when it is not empty."""

    spec: EpisodeSpec
    video_path: str = ""


@dataclass(frozen=True)
class Act:
    """Execute the first ``action_horizon`` actions of ``chunk`` (k, 7)."""

    chunk: np.ndarray


@dataclass(frozen=True)
class Close:
    """Close the env and exit."""


@dataclass(frozen=True)
class Observed:
    """The observation after a reset or a chunk is in the worker's shared-memory slot."""

    instruction: str
    steps: int
    sim_seconds: float


@dataclass(frozen=True)
class Finished:
    """The episode ended (success or step limit)."""

    success: bool
    steps: int
    wall_s: float
    video_path: str
    instruction: str
    shift: dict[str, Any] | None
    sim_seconds: float
    timing: dict[str, float] | None = None  # ChunkedEpisodeEnv.timing: seconds per part of the episode


@dataclass(frozen=True)
class Failed:
    """The worker raised; it exits after sending this."""

    error: str


# ------------------------------------------------------------------------------------------------ worker process
def write_video(path: str, frames: Sequence[np.ndarray], fps: int) -> str:
    """Write ``frames`` (H, W, 3) uint8 as an H.264 MP4 (atomically: a temporary file, then a rename)."""
    import imageio.v2 as imageio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.tmp.mp4"
    with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
        for f in frames:
            w.append_data(np.ascontiguousarray(f))
    os.replace(tmp, path)
    return path


def worker_main(
    index: int,
    conn: Connection,
    shm: Any,
    env_kwargs: dict[str, Any],
    video_fps: int,
    env_vars: dict[str, str],
    worker_init: Callable[[], Any] | None = None,
) -> None:
    """Subprocess loop: :class:`Begin` -> :class:`Observed`; :class:`Act` -> :class:`Observed` | :class:`Finished`."""
    os.environ.update(env_vars)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and closes us
    from gymnasium.vector.utils import write_to_shared_memory

    env: ChunkedEpisodeEnv | None = None
    video_path = ""
    t_start = 0.0
    try:
        if worker_init is not None:
            worker_init()
        env = ChunkedEpisodeEnv(**env_kwargs)
        space = env.observation_space
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            if isinstance(msg, Act):
                obs, _, terminated, truncated, info = env.step(msg.chunk)
                if terminated or truncated:
                    path = ""
                    if video_path and "frames" in info:
                        path = write_video(video_path, info["frames"], video_fps)
                    conn.send(
                        Finished(
                            bool(terminated), int(info["steps"]), time.perf_counter() - t_start, path,
                            info["instruction"], env.shift_description(), env.sim_seconds, dict(env.timing),
                        )
                    )  # fmt: skip
                else:
                    write_to_shared_memory(space, index, obs, shm)
                    conn.send(Observed(info["instruction"], int(info["steps"]), env.sim_seconds))
            elif isinstance(msg, Begin):
                video_path = msg.video_path
                t_start = time.perf_counter()
                obs, info = env.reset(options={"spec": msg.spec, "video": bool(video_path)})
                write_to_shared_memory(space, index, obs, shm)
                conn.send(Observed(info["instruction"], 0, env.sim_seconds))
            elif isinstance(msg, Close):
                break
            else:
                raise RuntimeError(f"unknown command {type(msg).__name__}")
    except Exception as err:  # noqa: BLE001 - reported to the parent, which restarts this worker
        with contextlib.suppress(Exception):
            conn.send(Failed(f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=6)}"))
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()
        with contextlib.suppress(Exception):
            conn.close()


# ------------------------------------------------------------------------------------------------ the pool
class State:
    """What a worker is doing, as the scheduler sees it."""

    IDLE = "idle"
    RESETTING = "resetting"  # a Begin was sent
    WAITING = "waiting"  # its observation is ready: it waits for the policy
    STEPPING = "stepping"  # an Act was sent


@dataclass
class Worker:
    """The scheduler's view of one worker process and the episode it runs."""

    index: int
    process: Any
    conn: Connection
    task: tuple[str, int] | None = None
    spec: EpisodeSpec | None = None
    spec_index: int = -1
    state: str = State.IDLE
    steps: int = 0
    instruction: str = ""
    since: float = 0.0
    started: float = 0.0

    @property
    def busy(self) -> bool:
        """Resetting or stepping: a reply is due."""
        return self.state in (State.RESETTING, State.STEPPING)


class Pool:
    """The subprocess workers and their shared-memory observation slots, with restart on error or death."""

    def __init__(
        self,
        n: int,
        env_kwargs: dict[str, Any],
        video_fps: int,
        context: str,
        worker_init: Callable[[], Any] | None = None,
    ) -> None:
        from lightning_vrob._optional import require

        vec_utils = require("gymnasium.vector.utils", "sim", "the rollout workers' shared memory")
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
        self.worker_init = worker_init
        space = ChunkedEpisodeEnv(**env_kwargs).observation_space
        self.shm = vec_utils.create_shared_memory(space, n=n, ctx=self.ctx)
        self.obs = vec_utils.read_from_shared_memory(space, self.shm, n=n)
        self.env_vars = {
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
            "MKL_NUM_THREADS": os.environ.get("MKL_NUM_THREADS", "1"),
        }
        for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS", "MUJOCO_EGL_DEVICE_ID"):
            if k in os.environ:
                self.env_vars[k] = os.environ[k]
        self.workers = [self._spawn(i) for i in range(n)]

    def _spawn(self, index: int) -> Worker:
        parent, child = self.ctx.Pipe()
        p = self.ctx.Process(
            target=worker_main,
            args=(index, child, self.shm, self.env_kwargs, self.video_fps, self.env_vars, self.worker_init),
            name=f"vrob-rollout-{index}",
            daemon=True,
        )
        p.start()
        child.close()
        return Worker(index, p, parent)

    def restart(self, w: Worker) -> Worker:
        """Kill ``w`` and start a fresh worker in its slot."""
        self._stop(w, graceful=False)
        new = self._spawn(w.index)
        self.workers[w.index] = new
        return new

    @staticmethod
    def _stop(w: Worker, graceful: bool) -> None:
        if graceful and w.process.is_alive():
            with contextlib.suppress(Exception):
                w.conn.send(Close())
            w.process.join(timeout=10)
        if w.process.is_alive():
            w.process.kill()
        w.process.join(timeout=10)
        with contextlib.suppress(Exception):
            w.conn.close()

    def close(self) -> None:
        for w in self.workers:
            self._stop(w, graceful=True)
