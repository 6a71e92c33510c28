"""The rollout scheduler: env workers paced independently, one batched policy call per chunk."""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections import deque
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import numpy as np

from lightning_vrob.conditions import is_view_intervention
from lightning_vrob.sim._lod import mesh_detail_tag
from lightning_vrob.sim.rollout._worker import (
    Act,
    Begin,
    Failed,
    Finished,
    Observed,
    Pool,
    State,
    Worker,
)
from lightning_vrob.sim.rollout.env import DEFAULT_ACTION_HORIZON
from lightning_vrob.sim.rollout.options import RolloutOptions
from lightning_vrob.sim.rollout.records import (
    EpisodeResult,
    EpisodeSpec,
    JsonlLog,
    RolloutContext,
    check_train_overlap,
    load_results,
)


@dataclass
class RolloutStats:
    """Run-level counters (filled by :func:`run_episodes` when passed as ``stats``).

    Attributes:
        episodes: episodes finished in this call (not the ones skipped as already done).
        policy_calls: batched policy calls.
        policy_rows: rows over all policy calls (mean batch = policy_rows / policy_calls).
        policy_seconds: time inside the policy.
        policy_errors: episodes failed by a policy error (an exception, a bad shape, a NaN/inf chunk).
        sim_seconds: time the workers spent in physics + rendering (sum over workers).
        build_seconds, reset_seconds, physics_seconds, render_seconds: the workers' time (sum over workers, finished
            episodes) in env builds, resets (init state, shift, wait steps), control steps and frames; the rest of
            ``num_workers * wall_s`` is waiting (for the policy, the scheduler), process start-up and video encoding.
        restarts: worker restarts after errors, crashes or timeouts.
        retries: episodes started again after their worker died.
        wall_s: wall time of the call.
    """

    episodes: int = 0
    policy_calls: int = 0
    policy_rows: int = 0
    policy_seconds: float = 0.0
    policy_errors: int = 0
    sim_seconds: float = 0.0
    build_seconds: float = 0.0
    reset_seconds: float = 0.0
    physics_seconds: float = 0.0
    render_seconds: float = 0.0
    restarts: int = 0
    retries: int = 0
    wall_s: float = 0.0


class RolloutScheduler:
    """Runs :class:`EpisodeSpec` lists on a pool of env workers with batched policy calls.

    One call of :meth:`run` starts the workers, schedules every episode and closes the workers. A worker that
    waits for actions joins the next policy batch; a worker still resetting never holds the batch back. A
    policy error fails the episodes of that call only (a NaN/inf row fails its own episode); a worker that dies
    gets its episode started again (``retry_crashes``); a silent worker is killed after ``worker_timeout_s``.

    Args:
        policy: object with ``predict_action_chunk(views, instruction, proprio) -> (B, T, 7)`` env-space actions
            (Tensor or array). If it has ``set_rollout_context(contexts)``, that is called before every batch
            with one :class:`RolloutContext` per row.
        options: the :class:`RolloutOptions`.

    Raises:
        TypeError: ``policy`` lacks ``predict_action_chunk``.
    """

    def __init__(self, policy: Any, options: RolloutOptions | None = None) -> None:
        if not callable(getattr(policy, "predict_action_chunk", None)):
            raise TypeError(
                "policy: expected an object with predict_action_chunk(views, instruction, proprio), "
                f"got {type(policy).__name__}"
            )
        self.policy = policy
        self.options = options if options is not None else RolloutOptions()

    # ------------------------------------------------------------------------------------------- run
    def run(
        self,
        specs: Iterable[EpisodeSpec],
        *,
        on_result: Callable[[EpisodeResult], None] | None = None,
        stats: RolloutStats | None = None,
    ) -> list[EpisodeResult]:
        """Run ``specs`` (duplicates by key run once); returns one result per unique spec, in ``specs`` order."""
        t_run = time.perf_counter()
        opt = self.options
        self._specs = _unique_specs(specs)
        check_train_overlap(self._specs, opt.train_init_states, opt.on_train_overlap)
        opt.check_substitutions(self._specs)
        self._env_kwargs = {**opt.env_kwargs, "instruction_source": opt.check_instructions(self._specs)}
        self._stats = stats if stats is not None else RolloutStats()
        self._on_result = on_result
        self._log = JsonlLog(opt.results_path)
        done: dict[str, EpisodeResult] = {}
        self._detail = mesh_detail_tag(opt.mesh_detail)
        if opt.results_path is not None:
            for r in load_results(opt.results_path):
                done[r.key] = r  # the last line per key wins
            other = sorted({r.mesh_detail for r in done.values()} - {self._detail})
            if other:
                raise ValueError(
                    f"results_path: {str(opt.results_path)!r} holds episodes rendered at mesh detail {other}, this "
                    f"run renders at {self._detail!r}; results of two details are never merged: use another file"
                )
            if opt.retry_errors:
                done = {k: r for k, r in done.items() if not r.error}
        self._results: dict[str, EpisodeResult] = dict(done)
        todo = [i for i, s in enumerate(self._specs) if s.key not in done]
        self._video_keys = _video_keys(self._specs, opt.video_episodes)
        self._video_dir = (
            Path(opt.video_dir)
            if opt.video_dir is not None
            else (Path(opt.results_path).parent / "videos" if opt.results_path is not None else None)
        )
        if todo:
            self._bar = None
            if opt.show_progress:
                from tqdm.auto import tqdm

                self._bar = tqdm(total=len(todo), desc="rollouts", unit="ep")
            try:
                with _torch_threads(opt.parent_threads):
                    self._schedule(todo)
            finally:
                if self._bar is not None:
                    self._bar.close()
        self._stats.wall_s = time.perf_counter() - t_run
        return [self._results[s.key] for s in self._specs]

    def _schedule(self, todo: list[int]) -> None:
        opt = self.options
        self._n_ok = 0
        self._attempts: dict[int, int] = {}
        self._device = _policy_device(self.policy, opt.device)
        self._set_ctx = getattr(self.policy, "set_rollout_context", None)
        self._ema_policy_s: float | None = None
        self._any_ready = False  # a worker of this run has finished a reset (see _crash)
        order = _order_for_reuse([self._specs[i] for i in todo])
        self._queue: deque[int] = deque(todo[j] for j in order)
        self._pool = Pool(min(opt.num_workers, len(todo)), self._env_kwargs, opt.video_fps, opt.start_method,
                          opt.worker_init)  # fmt: skip
        try:
            for w in self._pool.workers:
                self._start(w)
            while True:
                workers = self._pool.workers
                if not self._queue and all(w.state == State.IDLE for w in workers):
                    break
                # Batched policy call: when no worker is mid-chunk (workers still resetting never hold the batch),
                # or when the first waiting worker has waited as long as one policy call takes -- waiting for
                # stragglers pays off for an expensive policy, not for a cheap one.
                now = time.perf_counter()
                waiting = [w for w in workers if w.state == State.WAITING]
                stepping = any(w.state == State.STEPPING for w in workers)
                waited = now - min((w.since for w in waiting), default=now)
                limit = self._batch_limit()
                if waiting and (not stepping or waited >= limit):
                    self._policy_step(waiting)
                    continue
                busy = [w for w in workers if w.busy]
                if not busy:
                    for w in workers:
                        if w.state == State.IDLE and self._queue:
                            self._start(w)
                    continue
                timeout = 1.0 if not waiting else max(0.0, min(1.0, limit - waited))
                self._poll(busy, timeout)
        finally:
            self._pool.close()

    def _batch_limit(self) -> float:
        if self.options.batch_wait_s is not None:
            return self.options.batch_wait_s
        return math.inf if self._ema_policy_s is None else self._ema_policy_s

    # ------------------------------------------------------------------------------------------- episodes
    def _start(self, w: Worker) -> None:
        busy = {x.task for x in self._pool.workers if x.state != State.IDLE and x.task is not None}
        i = _pick(self._queue, self._specs, w, busy)
        if i is None:
            return
        spec = self._specs[i]
        now = time.perf_counter()
        w.spec, w.spec_index, w.state, w.steps, w.since, w.started = spec, i, State.RESETTING, 0, now, now
        w.task = (spec.suite, spec.task_id)
        try:
            w.conn.send(Begin(spec, self._video_path(spec)))
        except (BrokenPipeError, OSError) as err:
            self._crash(w, f"worker {w.index} unreachable: {err}")

    def _video_path(self, spec: EpisodeSpec) -> str:
        if spec.key not in self._video_keys or self._video_dir is None:
            return ""
        return str(self._video_dir / f"{spec.key.replace('/', '_')}.mp4")

    def _finish(self, result: EpisodeResult) -> None:
        self._results[result.key] = result
        self._log.append(result)
        st = self._stats
        st.episodes += 1
        self._n_ok += int(result.success)
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(success=f"{self._n_ok / st.episodes:.2f}")
        if self._on_result is not None:
            self._on_result(result)

    def _fail(self, w: Worker, why: str, *, restart: bool) -> None:
        """Record ``w``'s episode as failed with ``why`` (no retry); restart the worker if asked; go on."""
        spec = w.spec
        if spec is not None:
            self._finish(
                EpisodeResult.failed(
                    spec, why, steps=w.steps, wall_s=time.perf_counter() - w.started, worker=w.index,
                    attempts=self._attempts.get(w.spec_index, 1), mesh_detail=self._detail,
                )
            )  # fmt: skip
        if restart:
            self._stats.restarts += 1
            w = self._pool.restart(w)
        else:
            w.state, w.spec, w.spec_index = State.IDLE, None, -1
        self._start(w)

    def _crash(self, w: Worker, why: str) -> None:
        """``w`` died or is unreachable: start its episode again (up to ``retry_crashes`` times), else fail it.

        Raises:
            RuntimeError: no worker of this run has finished a reset yet: the workers cannot start at all (a retry
                would die the same way for every episode), e.g. a script that calls ``run_episodes`` at module level.
        """
        if not self._any_ready:
            raise RuntimeError(
                f"{why}, before any worker of this run finished its first reset: the env workers cannot start. Their "
                "own error is printed above (stderr). A common cause: the script calls run_episodes (or trains with "
                "ClosedLoopEvalCallback) at module level; workers start with "
                f"{self.options.start_method!r}, which imports the main module again in each worker, so the call "
                "must sit under `if __name__ == \"__main__\":` (Python: 'not using the proper idiom in the main module')"
            )
        attempt = self._attempts.get(w.spec_index, 1)
        if w.spec is not None and attempt <= self.options.retry_crashes:
            self._attempts[w.spec_index] = attempt + 1
            self._queue.appendleft(w.spec_index)
            self._stats.retries += 1
            self._stats.restarts += 1
            self._start(self._pool.restart(w))
            return
        self._fail(w, f"{why} (attempt {attempt})" if attempt > 1 else why, restart=True)

    # ------------------------------------------------------------------------------------------- policy
    def _policy_step(self, waiting: list[Worker]) -> None:
        st, opt = self._stats, self.options
        views, proprio = _to_views(self._pool.obs, [w.index for w in waiting], self._device)
        try:
            views = _apply_interventions(views, waiting, opt.substitution_bank)
        except ValueError as err:  # a substitute the bank cannot give (e.g. only the episode's own instruction)
            for w in waiting:
                self._fail(w, f"view intervention failed: {err}", restart=False)
            return
        t0 = time.perf_counter()
        try:
            if self._set_ctx is not None:
                self._set_ctx([RolloutContext(w.spec, w.steps, w.index, w.process.pid) for w in waiting])
            chunks = _call_policy(self.policy, views, [w.instruction for w in waiting], proprio, len(waiting),
                                  check_finite=False)  # fmt: skip
        except Exception as err:  # noqa: BLE001 - a policy error fails this call's episodes, the others go on
            st.policy_errors += len(waiting)
            for w in waiting:
                self._fail(w, f"policy error: {type(err).__name__}: {err}", restart=False)
            return
        dt = time.perf_counter() - t0
        st.policy_seconds += dt
        self._ema_policy_s = dt if self._ema_policy_s is None else 0.8 * self._ema_policy_s + 0.2 * dt
        st.policy_calls += 1
        st.policy_rows += len(waiting)
        finite = np.isfinite(chunks).all(axis=(1, 2))
        for w, chunk, ok in zip(waiting, chunks, finite, strict=True):
            if not ok:
                st.policy_errors += 1
                self._fail(w, "policy error: predict_action_chunk returned NaN/inf actions", restart=False)
                continue
            w.state, w.since = State.STEPPING, time.perf_counter()
            try:
                w.conn.send(Act(chunk[: opt.action_horizon]))
            except (BrokenPipeError, OSError):
                pass  # the death is picked up by _poll

    # ------------------------------------------------------------------------------------------- replies
    def _poll(self, busy: list[Worker], timeout: float) -> None:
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
                    self._crash(w, f"worker {w.index} died (exit code {code}) during {w.state}")
                    continue
                self._on_message(w, msg)
            elif w.process.sentinel in ready or not w.process.is_alive():
                if w.conn.poll():  # its last message arrives before the EOF: read it next round
                    continue
                self._crash(w, f"worker {w.index} died (exit code {w.process.exitcode}) during {w.state}")
            elif now - w.since > self.options.worker_timeout_s:
                self._fail(
                    w, f"worker {w.index} timed out after {self.options.worker_timeout_s:g} s during {w.state}",
                    restart=True,
                )  # fmt: skip

    def _on_message(self, w: Worker, msg: Any) -> None:
        self._any_ready = self._any_ready or isinstance(msg, (Observed, Finished))
        if isinstance(msg, Observed):
            w.state, w.instruction, w.steps, w.since = State.WAITING, msg.instruction, msg.steps, time.perf_counter()
        elif isinstance(msg, Finished):
            self._stats.sim_seconds += msg.sim_seconds
            for part, seconds in (msg.timing or {}).items():
                name = f"{part}_seconds"
                if hasattr(self._stats, name):
                    setattr(self._stats, name, getattr(self._stats, name) + seconds)
            spec = w.spec
            self._finish(
                EpisodeResult(
                    spec.suite, spec.task_id, spec.init_state, spec.condition, spec.seed, spec.severity,
                    success=msg.success, steps=msg.steps, wall_s=float(msg.wall_s), instruction=msg.instruction,
                    video_path=msg.video_path, worker=w.index, shift=msg.shift,
                    attempts=self._attempts.get(w.spec_index, 1), mesh_detail=self._detail, variant=spec.variant,
                    start=spec.start,
                )
            )  # fmt: skip
            w.state, w.spec, w.spec_index = State.IDLE, None, -1
            self._start(w)
        elif isinstance(msg, Failed):
            self._fail(w, msg.error.strip(), restart=True)
        else:
            self._fail(w, f"unexpected reply {type(msg).__name__} from worker {w.index}", restart=True)


# ------------------------------------------------------------------------------------------------ helpers
@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``n`` for the block (0: unchanged), restored after."""
    import torch

    before = torch.get_num_threads()
    if n <= 0 or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _unique_specs(specs: Iterable[EpisodeSpec]) -> list[EpisodeSpec]:
    out: list[EpisodeSpec] = []
    seen: set[str] = set()
    for s in specs:
        if not isinstance(s, EpisodeSpec):
            raise TypeError(f"specs: expected EpisodeSpec items, got {type(s).__name__}")
        if s.key not in seen:
            seen.add(s.key)
            out.append(s)
    return out


def _video_keys(specs: Sequence[EpisodeSpec], per_condition: int) -> set[str]:
    keys: set[str] = set()
    count: dict[str, int] = {}
    for s in specs:
        if count.get(s.condition, 0) < per_condition:
            count[s.condition] = count.get(s.condition, 0) + 1
            keys.add(s.key)
    return keys


def _order_for_reuse(specs: Sequence[EpisodeSpec]) -> list[int]:
    """Indices of ``specs`` grouped by task (then condition) so each worker builds few envs."""
    return sorted(range(len(specs)), key=lambda i: (specs[i].suite, specs[i].task_id, specs[i].condition, i))


def _pick(queue_: deque[int], specs: Sequence[EpisodeSpec], w: Worker, busy_tasks: set[tuple[str, int]]) -> int | None:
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


def _apply_interventions(views: dict[str, Any], rows: Sequence[Worker], bank: Any = None) -> dict[str, Any]:
    """The rows' view interventions on the policy's batch (``swap_<view>`` rows take their frame from ``bank``)."""
    conditions = [w.spec.condition for w in rows]
    if not any(is_view_intervention(c) for c in conditions):
        return views
    import torch

    from lightning_vrob.conditions import parse_condition
    from lightning_vrob.views import apply_intervention

    out = {k: v.clone() for k, v in views.items()}
    for cond in sorted(set(conditions)):
        if not is_view_intervention(cond):
            continue
        idx = [i for i, c in enumerate(conditions) if c == cond]
        sel = torch.tensor(idx, device=views["third"].device)
        substitute = None
        c = parse_condition(cond)
        if c.kind == "swap":
            assert c.view is not None
            frames = np.stack([bank.frame(rows[i].spec, c.view, rows[i].steps, rows[i].instruction) for i in idx])
            substitute = torch.from_numpy(frames).to(views[c.view].device).permute(0, 3, 1, 2).float().div_(255.0)
        sub = apply_intervention({k: v[sel] for k, v in views.items()}, cond, substitute)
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


def _call_policy(
    policy: Any,
    views: dict[str, Any],
    instructions: list[str],
    proprio: Any,
    batch: int,
    *,
    check_finite: bool = True,
) -> np.ndarray:
    """The policy's (B, T, 7) float64 chunk; raises ValueError on a wrong shape (and NaN/inf if ``check_finite``)."""
    import torch

    with torch.no_grad():
        out = policy.predict_action_chunk(views, instructions, proprio)
    # float64 end to end: a float32 round trip would perturb replayed action sequences
    arr = out.detach().cpu().double().numpy() if isinstance(out, torch.Tensor) else np.asarray(out, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[:, None, :]
    if arr.ndim != 3 or arr.shape[0] != batch or arr.shape[2] != 7 or arr.shape[1] < 1:
        raise ValueError(f"policy.predict_action_chunk: expected (B={batch}, T, 7) env-space actions, got {arr.shape}")
    if check_finite and not np.isfinite(arr).all():
        raise ValueError("policy.predict_action_chunk: returned NaN/inf actions")
    return arr


# ------------------------------------------------------------------------------------------------ public API
def run_episodes(
    policy: Any,
    specs: Iterable[EpisodeSpec],
    *,
    num_workers: int = 2,
    results_path: str | os.PathLike | None = None,
    image_size: int = 128,
    action_horizon: int = DEFAULT_ACTION_HORIZON,
    max_steps: int | None = None,
    reset: str | None = None,
    mesh_detail: int | str | None = None,
    video_episodes: int = 0,
    video_dir: str | os.PathLike | None = None,
    video_fps: int = 20,
    device: Any = None,
    worker_timeout_s: float = 900.0,
    batch_wait_s: float | None = None,
    retry_errors: bool = False,
    retry_crashes: int = 1,
    show_progress: bool = False,
    on_result: Callable[[EpisodeResult], None] | None = None,
    stats: RolloutStats | None = None,
    context: str | None = None,
    worker_init: Callable[[], Any] | None = None,
    train_init_states: Iterable[tuple[str, int, int]] | None = None,
    on_train_overlap: str = "raise",
    policy_threads: int | None = None,
    instruction_source: str = "auto",
    train_instructions: Collection[str] | None = None,
    on_instruction_mismatch: str = "raise",
    substitution_bank: Any = None,
) -> list[EpisodeResult]:
    """Run episodes in subprocess workers with batched policy calls (see :mod:`lightning_vrob.sim.rollout`).

    A thin wrapper: ``RolloutScheduler(policy, RolloutOptions(...)).run(specs, on_result=..., stats=...)``; the
    keyword arguments are the fields of :class:`RolloutOptions`.

    Args:
        policy: see :class:`RolloutScheduler`.
        specs: the episodes (duplicates by key are run once).
        on_result: called with each new result (in completion order).
        stats: filled with run counters.
        **options: see :class:`RolloutOptions`.

    Returns:
        One :class:`EpisodeResult` per unique spec, in ``specs`` order. Episodes that a policy error, a worker
        exception, a repeated worker death or a timeout stopped carry the reason in ``error``.

    Raises:
        ValueError: an option out of range, an evaluated episode starts from a training init state, or an evaluated
            task's instruction is not among ``train_instructions``.
        TypeError: ``policy`` lacks ``predict_action_chunk`` or a spec is not an :class:`EpisodeSpec`.
    """
    options = RolloutOptions(
        num_workers=num_workers, results_path=results_path, image_size=image_size, action_horizon=action_horizon,
        max_steps=max_steps, reset=reset, mesh_detail=mesh_detail, video_episodes=video_episodes, video_dir=video_dir, video_fps=video_fps,
        device=device, worker_timeout_s=worker_timeout_s, batch_wait_s=batch_wait_s, retry_errors=retry_errors,
        retry_crashes=retry_crashes, show_progress=show_progress, context=context, worker_init=worker_init,
        train_init_states=train_init_states, on_train_overlap=on_train_overlap, policy_threads=policy_threads,
        instruction_source=instruction_source, train_instructions=train_instructions,
        on_instruction_mismatch=on_instruction_mismatch, substitution_bank=substitution_bank,
    )  # fmt: skip
    return RolloutScheduler(policy, options).run(specs, on_result=on_result, stats=stats)


def success_rate(results: Sequence[EpisodeResult], condition: str | None = None) -> float:
    """Fraction of successful episodes among the completed ones (optionally of one condition).

    Episodes with an ``error`` are not completed and are left out; nan when none is completed.
    """
    sel = [r for r in results if (condition is None or r.condition == condition) and not r.error]
    return float(sum(r.success for r in sel) / len(sel)) if sel else math.nan


def summarize(results: Sequence[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Per condition: ``success`` (over completed episodes), ``success_lo``/``success_hi`` (95 % Wilson),
    ``episodes`` (all), ``completed`` and ``errors``; computed by :func:`lightning_vrob.metrics.success_stats`."""
    from lightning_vrob.metrics import success_stats

    out: dict[str, dict[str, float]] = {}
    for cond, by_suite in sorted(success_stats(results).items()):
        s = by_suite["all"]
        out[cond] = {
            "success": s.rate,
            "success_lo": s.lo,
            "success_hi": s.hi,
            "episodes": float(s.episodes),
            "completed": float(s.completed),
            "errors": float(s.crashed),
        }
    return out
