"""Rollout runner: expert replay reproduces the expert, crash recovery, resume, interventions, validation.

Tests marked ``sim`` run LIBERO; the others run the scheduler on a MuJoCo-free registered suite (``vrob_line``,
below), so policy errors, worker deaths, hangs and interrupts are tested in seconds.
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from lightning_vrob.sim import TaskInfo, register_suite  # noqa: E402
from lightning_vrob.sim.expert import ExpertReplayPolicy, record_expert_actions  # noqa: E402
from lightning_vrob.sim.rollout import (  # noqa: E402
    ChunkedEpisodeEnv,
    EpisodeResult,
    EpisodeSpec,
    RolloutOptions,
    RolloutScheduler,
    RolloutStats,
    load_results,
    run_episodes,
    summarize,
)
from lightning_vrob.sim.rollout._worker import write_video  # noqa: E402
from lightning_vrob.sim.rollout.runner import _call_policy  # noqa: E402

SPECS = [EpisodeSpec("libero_object", 0, 0), EpisodeSpec("libero_object", 0, 1), EpisodeSpec("libero_object", 1, 0)]


# ------------------------------------------------------------------------------------------ a MuJoCo-free suite
LINE = "vrob_line"
HANG_TASK = 3  # its step sleeps: a simulator that stopped answering


class _LineEnv:
    """A :class:`~lightning_vrob.sim.envs.SimEnv` stand-in: a point moves by the action's x each step and the
    episode succeeds at ``x >= 3 + task_id``; frames show the position as a grey level."""

    def __init__(self, task_id: int, image_size: int) -> None:
        self.task_id, self.image_size = task_id, image_size
        self.info = _line_info(task_id)
        self.hard_reset = False
        self.x, self.steps, self.succeeded = 0.0, 0, False

    max_steps = 30

    @property
    def instruction(self) -> str:
        return self.info.instruction

    def reset(self, init_state: int, seed: int | None = None, shift: object = None) -> None:
        self.x, self.steps, self.succeeded = 0.0, 0, False

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        if self.task_id == HANG_TASK:
            time.sleep(600)
        self.x += float(action[0])
        self.steps += 1
        self.succeeded = self.succeeded or self.x >= 3 + self.task_id
        return {}, self.succeeded

    def render(self, views: tuple[str, ...] = ("third", "wrist")) -> dict[str, np.ndarray]:
        v = np.uint8(min(255, 20 * self.steps + 1))
        return {k: np.full((self.image_size, self.image_size, 3), v, np.uint8) for k in views}

    def proprio(self) -> np.ndarray:
        return np.full(8, self.x, np.float32)

    def close(self) -> None:
        pass


def _line_info(task_id: int) -> TaskInfo:
    return TaskInfo(LINE, task_id, f"line{task_id}", f"move right {3 + task_id}", "", 0, _LineEnv.max_steps)


def _make_line_env(task_id: int, *, image_size: int = 128, **_: object) -> _LineEnv:
    return _LineEnv(task_id, image_size)


def register_line_suite() -> None:
    """``worker_init`` of the tests below: workers do not see the parent's registrations."""
    register_suite(LINE, _make_line_env, num_tasks=4, describe=_line_info)


class LinePolicy:
    """Moves right (x = 1) every step; ``bad_call``: the policy call (1-based) that fails with ``failure``;
    ``kill``: spec keys whose worker is SIGKILLed at their first call of each of the first ``kill[key]`` starts."""

    def __init__(self, bad_call: int | None = None, failure: str = "nan", kill: dict[str, int] | None = None):
        self.bad_call, self.failure, self.kill = bad_call, failure, dict(kill or {})
        self.calls, self.batches = 0, []
        self._contexts: list = []

    def set_rollout_context(self, contexts):
        self._contexts = list(contexts)

    def predict_action_chunk(self, views, instruction, proprio=None):
        self.calls += 1
        keys = [c.spec.key for c in self._contexts]
        self.batches.append(keys)
        for c in self._contexts:
            if c.step == 0 and self.kill.get(c.spec.key, 0) > 0:
                self.kill[c.spec.key] -= 1
                os.kill(c.worker_pid, signal.SIGKILL)
        out = np.zeros((len(instruction), 8, 7))
        out[:, :, 0] = 1.0
        if self.calls == self.bad_call:
            if self.failure == "raise":
                raise RuntimeError("CUDA error: an illegal memory access")
            if self.failure == "interrupt":
                raise KeyboardInterrupt
            out[0, 3, 2] = np.nan  # one NaN in the first row only
        return out


def _line_specs(tasks=(0, 1, 2), inits=(0, 1)) -> list[EpisodeSpec]:
    return [EpisodeSpec(LINE, t, i, seed=10 * t + i) for t in tasks for i in inits]


def _line_run(policy, specs, **kw):
    kw.setdefault("num_workers", 2)
    kw.setdefault("image_size", 16)
    return run_episodes(policy, specs, worker_init=register_line_suite, **kw)


class _SlowLinePolicy(LinePolicy):
    """Moves 0.2 per step and takes 0.5 s per call: a task-2 episode (x >= 5) needs 25 steps, 4 calls of 8 actions,
    so a second worker that starts up to ~1.5 s after the first still meets it at a policy call."""

    def predict_action_chunk(self, views, instruction, proprio=None):
        time.sleep(0.5)
        out = super().predict_action_chunk(views, instruction, proprio)
        out[:, :, 0] = 0.2
        return out


def test_inf_batch_wait_batches_workers_that_step_together(tmp_path):
    policy, stats = _SlowLinePolicy(), RolloutStats()
    results = _line_run(policy, _line_specs(tasks=(2,), inits=(0, 1)), stats=stats, batch_wait_s=float("inf"))
    assert [(r.success, r.steps) for r in results] == [(True, 25), (True, 25)]
    assert max(len(b) for b in policy.batches) == 2  # both workers' rows in one call
    assert stats.policy_rows == 8 > stats.policy_calls  # 4 calls per episode, fewer than 8 calls in all


def test_policy_nan_fails_only_that_row_and_exception_only_that_call(tmp_path):
    specs = _line_specs()
    policy = LinePolicy(bad_call=2)
    stats = RolloutStats()
    path = tmp_path / "r.jsonl"
    results = _line_run(policy, specs, results_path=path, stats=stats)
    nan_key = policy.batches[1][0]
    by_key = {r.key: r for r in results}
    assert "NaN/inf" in by_key[nan_key].error and not by_key[nan_key].success
    ok = [r for r in results if r.key != nan_key]
    assert len(ok) == 5 and all(r.success and r.error == "" and r.steps == 3 + r.task_id for r in ok)
    assert stats.policy_errors == 1 and stats.restarts == 0  # a policy error restarts no worker
    assert {r["seed"]: r["error"] for r in map(json.loads, path.read_text().splitlines())} == {
        r.seed: r.error for r in results
    }  # every episode recorded once, as returned
    s = summarize(results)["clean"]
    assert (s["episodes"], s["completed"], s["errors"], s["success"]) == (6.0, 5.0, 1.0, 1.0)

    policy = LinePolicy(bad_call=3, failure="raise")
    results = _line_run(policy, specs)
    failed = {r.key for r in results if r.error}
    assert failed == set(policy.batches[2]) and failed  # exactly the rows of the failing call
    assert all("policy error: RuntimeError: CUDA error" in r.error for r in results if r.error)
    assert all(r.success for r in results if not r.error)


def test_worker_death_is_retried_once(tmp_path):
    specs = _line_specs(tasks=(0, 1), inits=(0, 1))
    once, twice = specs[0].key, specs[3].key
    policy = LinePolicy(kill={once: 1, twice: 2})
    stats = RolloutStats()
    results = {r.key: r for r in _line_run(policy, specs, stats=stats)}
    assert results[once].success and results[once].error == "" and results[once].attempts == 2
    assert not results[twice].success and "died (exit code -9)" in results[twice].error
    assert "(attempt 2)" in results[twice].error and results[twice].attempts == 2
    assert all(results[s.key].success and results[s.key].attempts == 1 for s in specs[1:3])
    assert (stats.retries, stats.restarts) == (2, 3)
    none = RolloutStats()
    results = {r.key: r for r in _line_run(LinePolicy(kill={once: 1}), specs, stats=none, retry_crashes=0)}
    assert "died" in results[once].error and none.retries == 0


def test_hanging_worker_is_killed_after_the_timeout():
    specs = [EpisodeSpec(LINE, HANG_TASK, 0), *_line_specs(tasks=(0, 1), inits=(0,))]
    stats = RolloutStats()
    t0 = time.perf_counter()
    # 8 s: a line worker is up and answering in ~1 s even with a cold forkserver (the hung one waits it out)
    results = _line_run(LinePolicy(), specs, worker_timeout_s=8.0, stats=stats)
    assert time.perf_counter() - t0 < 300  # the hung step sleeps 600 s
    hung = results[0]
    assert not hung.success and "timed out after 8 s during stepping" in hung.error, hung
    assert all(r.success and r.error == "" for r in results[1:])
    assert stats.restarts == 1 and stats.retries == 0  # a hang is not retried


def test_interrupt_keeps_finished_records_and_resume_runs_the_rest(tmp_path):
    specs = _line_specs(tasks=(0, 1, 2), inits=(0, 1, 2))
    path = tmp_path / "r.jsonl"
    # Every episode here needs one policy call, and a call batches one or two of the 2 workers' episodes: 9
    # episodes take 5 to 9 calls, depending on how the workers' timing batches them. Call 4 always happens, and
    # before it at least one episode has finished (a worker's second call follows its first episode's record)
    # and at most 6 have: the bounds asserted below hold on any machine. (Call 8 did not happen on CI's.)
    with pytest.raises(KeyboardInterrupt):
        _line_run(LinePolicy(bad_call=4, failure="interrupt"), specs, results_path=path)
    first = path.read_text().splitlines()
    assert 0 < len(first) < len(specs)
    policy = LinePolicy()
    results = _line_run(policy, specs, results_path=path)
    lines = path.read_text().splitlines()
    assert lines[: len(first)] == first  # never rewritten
    keys = [EpisodeResult.from_dict(json.loads(x)).key for x in lines]
    assert sorted(keys) == sorted(s.key for s in specs)  # every episode once: none lost, none duplicated
    assert all(r.success for r in results)
    assert {k for b in policy.batches for k in b}.isdisjoint(
        EpisodeResult.from_dict(json.loads(x)).key for x in first
    )  # finished episodes were not run again


def test_train_overlap_and_options_validation():
    specs = _line_specs(tasks=(0,), inits=(0, 5))
    with pytest.raises(ValueError, match=r"run_episodes: 1 evaluated \(suite, task_id, init_state\) are training "
                       r"episodes: \('vrob_line', 0, 5\).*on_train_overlap='warn'"):  # fmt: skip
        run_episodes(LinePolicy(), specs, train_init_states=frozenset({(LINE, 0, 5), (LINE, 1, 0)}))
    with pytest.warns(UserWarning, match="training episodes"):
        results = _line_run(LinePolicy(), specs, train_init_states={(LINE, 0, 5)}, on_train_overlap="warn")
    assert all(r.success for r in results)
    with pytest.raises(ValueError, match=r"on_train_overlap: expected 'raise' or 'warn', got 'ignore'"):
        RolloutOptions(on_train_overlap="ignore")
    with pytest.raises(ValueError, match=r"reset: expected None, 'soft' or 'hard', got 'warm'"):
        RolloutOptions(reset="warm")
    with pytest.raises(ValueError, match=r"retry_crashes: expected an int >= 0, got -1"):
        RolloutOptions(retry_crashes=-1)
    with pytest.raises(ValueError, match=r"worker_init: expected None or a callable, got str"):
        RolloutOptions(worker_init="register")
    assert RolloutOptions(reset="hard").env_kwargs["reset"] == "hard"
    with pytest.raises(TypeError, match="predict_action_chunk"):
        RolloutScheduler(object())


@pytest.mark.parametrize("reset", ["soft", "hard"])
def test_reset_mode_reaches_the_env(reset):
    register_line_suite()
    env = ChunkedEpisodeEnv(image_size=16, reset=reset)
    env.reset(options={"spec": EpisodeSpec(LINE, 0, 0)})
    assert env.sim_env.hard_reset is (reset == "hard")
    default = ChunkedEpisodeEnv(image_size=16)
    default.reset(options={"spec": EpisodeSpec(LINE, 0, 0)})
    assert default.sim_env.hard_reset is False  # None: make_env's default


# ------------------------------------------------------------------------------------------ LIBERO (sim)
@pytest.fixture(scope="module")
def expert():
    pytest.importorskip("libero.libero.envs")
    actions, episodes = record_expert_actions(SPECS)
    assert all(e.success for e in episodes.values()), {k: e.error for k, e in episodes.items()}
    return actions, episodes


@pytest.mark.sim
def test_replay_reproduces_expert_and_resume(expert, tmp_path):
    actions, episodes = expert
    policy = ExpertReplayPolicy(actions)
    path = tmp_path / "results.jsonl"
    stats = RolloutStats()
    results = run_episodes(policy, SPECS, num_workers=2, results_path=path, stats=stats, batch_wait_s=float("inf"))
    assert [r.key for r in results] == [s.key for s in SPECS]
    for r in results:
        ep = episodes[r.key]
        assert r.error == "" and r.success, r
        assert r.steps == ep.steps  # same actions, same physics: success at exactly the same step
        assert r.instruction.startswith("pick the ")
    # batch_wait_s=inf batches the workers that are stepping, not one still resetting: whether the two workers'
    # steps overlap here depends on how long the other's env build takes (under load it can outlast a whole
    # episode), so batching itself is checked deterministically on the line suite
    # (test_inf_batch_wait_batches_workers_that_step_together)
    assert stats.policy_rows >= stats.policy_calls > 0
    assert stats.restarts == 0
    lines = path.read_text().splitlines()
    assert len(lines) == 3 and all(json.loads(x)["success"] for x in lines)
    assert summarize(results)["clean"]["success"] == 1.0

    # resume: all done -> no worker, no policy call; a torn last line is tolerated
    with open(path, "a") as fh:
        fh.write('{"suite": "libero_object", "task_id"')
    assert len(load_results(path)) == 3
    calls = policy.calls
    again = run_episodes(policy, SPECS, num_workers=2, results_path=path)
    assert policy.calls == calls
    assert [(r.key, r.success, r.steps) for r in again] == [(r.key, r.success, r.steps) for r in results]


class _KillingPolicy(ExpertReplayPolicy):
    """Replays the expert, kills the worker of one episode mid-way (``kills`` times), records what it saw."""

    def __init__(self, actions, kill_key, kill_at=16, kills=2):
        super().__init__(actions)
        self.kill_key, self.kill_at, self.kills = kill_key, kill_at, kills
        self.seen: dict[str, list[float]] = {}

    def predict_action_chunk(self, views, instruction, proprio=None):
        assert proprio.shape == (len(instruction), 8)
        for row, ctx in enumerate(self._contexts):
            self.seen.setdefault(ctx.spec.key, []).append(float(views["wrist"][row].abs().sum()))
            if ctx.spec.key == self.kill_key and ctx.step >= self.kill_at and self.kills > 0:
                self.kills -= 1
                os.kill(ctx.worker_pid, signal.SIGKILL)
        return super().predict_action_chunk(views, instruction, proprio)


@pytest.mark.sim
def test_worker_crash_exception_and_intervention(expert, tmp_path):
    actions, _ = expert
    killed = SPECS[0]
    blackout = EpisodeSpec("libero_object", 0, 1, condition="blackout_wrist")
    bad = EpisodeSpec("libero_object", 0, 77)  # the task has 50 init states: the worker raises
    actions = dict(actions)
    actions[blackout.key] = actions[SPECS[1].key]
    policy = _KillingPolicy(actions, killed.key)
    stats = RolloutStats()
    path = tmp_path / "r.jsonl"
    results = run_episodes(policy, [killed, blackout, bad], num_workers=2, results_path=path, stats=stats)
    by_key = {r.key: r for r in results}
    r_kill = by_key[killed.key]  # killed, retried, killed again: recorded as failed
    assert not r_kill.success and "died" in r_kill.error and r_kill.steps >= 16 and r_kill.attempts == 2
    r_bad = by_key[bad.key]
    assert not r_bad.success and "init_state" in r_bad.error and r_bad.attempts == 1  # an exception: no retry
    r_black = by_key[blackout.key]
    assert r_black.success and r_black.error == ""  # replayed actions do not look at the views
    assert max(policy.seen[blackout.key]) == 0.0  # the policy saw a black wrist view
    assert min(policy.seen[killed.key]) > 0.0
    assert (stats.restarts, stats.retries) == (3, 1)
    assert len(load_results(path)) == 3
    # the failed episodes are recorded as finished: a rerun does not retry them, unless asked to
    assert run_episodes(policy, [killed, bad], num_workers=1, results_path=path)[0].error == r_kill.error
    policy.kills = 1  # killed once more: the retry succeeds
    again = run_episodes(policy, [killed], num_workers=1, results_path=path, retry_errors=True)
    assert again[0].success and again[0].error == "" and again[0].attempts == 2
    assert len(load_results(path)) == 4 and load_results(path)[-1].key == killed.key


@pytest.mark.sim
def test_gymnasium_env_interface_and_video(tmp_path):
    import gymnasium as gym
    import imageio.v2 as imageio

    env = ChunkedEpisodeEnv(image_size=64, action_horizon=4, max_steps=6)
    assert isinstance(env, gym.Env)
    try:
        obs, info = env.reset(options={"spec": EpisodeSpec("libero_object", 2, 0), "video": True})
        assert env.observation_space.contains(obs)
        assert info["instruction"] == "pick the salad dressing and place it in the basket"
        wait = np.tile([0, 0, 0, 0, 0, 0, -1.0], (4, 1))
        obs, reward, terminated, truncated, info = env.step(wait)
        assert (reward, terminated, truncated, info["steps"]) == (0.0, False, False, 4)
        assert "frames" not in info
        _, _, terminated, truncated, info = env.step(wait)
        assert truncated and not terminated and info["steps"] == 6
        frames = info["frames"]  # the reset frame and one per step, third | wrist side by side
        assert len(frames) == 7 and frames[0].shape == (64, 128, 3)
        with pytest.raises(ValueError, match="action"):
            env.step(np.zeros((4, 6)))
        # a clean episode without video on the same env: no frames, and the env is reused (same object)
        sim = env.sim_env
        env.reset(options={"spec": EpisodeSpec("libero_object", 2, 1)})
        assert env.sim_env is sim
        *_, info = env.step(np.tile([0, 0, 0, 0, 0, 0, -1.0], (8, 1)))
        assert "frames" not in info and info["steps"] == 4  # the chunk is cut at the action horizon
    finally:
        env.close()
    path = write_video(str(tmp_path / "v" / "ep.mp4"), frames, fps=20)
    reader = imageio.get_reader(path)
    assert reader.get_data(0).shape == (64, 128, 3) and reader.count_frames() == 7


def test_validation():
    with pytest.raises(ValueError, match="condition"):
        EpisodeSpec("libero_object", 0, 0, condition="rain")
    with pytest.raises(ValueError, match="severity"):
        EpisodeSpec("libero_object", 0, 0, condition="camera", severity=9)
    with pytest.raises(ValueError, match="init_state"):
        EpisodeSpec("libero_object", 0, -1)
    EpisodeSpec("libero_object", 0, 0, condition="blur_third_6")
    with pytest.raises(TypeError, match="predict_action_chunk"):
        run_episodes(object(), SPECS)
    with pytest.raises(ValueError, match="num_workers"):
        run_episodes(ExpertReplayPolicy({}), SPECS, num_workers=0)
    with pytest.raises(ValueError, match="video_dir"):
        run_episodes(ExpertReplayPolicy({}), SPECS, video_episodes=1)
    r = EpisodeResult.failed(SPECS[0], "boom")
    assert EpisodeResult.from_dict(json.loads(r.to_json())) == r


class _ConstPolicy:
    def __init__(self, out):
        self.out = out

    def predict_action_chunk(self, views, instruction, proprio=None):
        return self.out


def test_policy_output_checks():
    import torch

    views = {"third": torch.zeros(2, 3, 8, 8), "wrist": torch.zeros(2, 3, 8, 8)}
    ok = _call_policy(_ConstPolicy(torch.zeros(2, 8, 7)), views, ["a", "b"], torch.zeros(2, 8), 2)
    assert ok.shape == (2, 8, 7) and ok.dtype == np.float64
    for bad in (np.zeros((2, 8, 6)), np.zeros((3, 8, 7)), np.full((2, 8, 7), np.nan)):
        with pytest.raises(ValueError, match="predict_action_chunk"):
            _call_policy(_ConstPolicy(bad), views, ["a", "b"], torch.zeros(2, 8), 2)


@pytest.mark.sim
def test_workers_that_cannot_start_stop_the_run_at_once(tmp_path):
    # a user's script calling run_episodes at module level (no __main__ guard): every worker re-imports the script
    # and dies before its first reset; the run stops at once saying why, instead of retrying and failing each episode
    import subprocess
    import sys

    pytest.importorskip("libero.libero.envs")
    script = tmp_path / "unguarded.py"
    script.write_text(
        "import torch\n"
        "from lightning_vrob.sim.rollout import EpisodeSpec, run_episodes\n"
        "class Zero:\n"
        "    def predict_action_chunk(self, views, instruction, proprio=None):\n"
        "        return torch.zeros(len(instruction), 8, 7)\n"
        "specs = [EpisodeSpec('libero_spatial', 0, i) for i in (30, 31, 32, 33)]\n"
        "run_episodes(Zero(), specs, num_workers=2)\n"
    )
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode != 0
    assert "before any worker of this run finished its first reset" in proc.stderr
    assert 'if __name__ == "__main__":' in proc.stderr and "proper idiom" in proc.stderr  # Python's own error too
    assert time.perf_counter() - t0 < 120
