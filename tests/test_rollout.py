"""Rollout runner: expert replay reproduces the expert, crash recovery, resume, interventions, validation."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

pytest.importorskip("libero.libero.envs")
pytest.importorskip("gymnasium")

from lightning_vrob.sim.expert import ExpertReplayPolicy, record_expert_actions  # noqa: E402
from lightning_vrob.sim.rollout import (  # noqa: E402
    ChunkedEpisodeEnv,
    EpisodeResult,
    EpisodeSpec,
    RolloutStats,
    load_results,
    run_episodes,
    summarize,
)

pytestmark = pytest.mark.sim

SPECS = [EpisodeSpec("libero_object", 0, 0), EpisodeSpec("libero_object", 0, 1), EpisodeSpec("libero_object", 1, 0)]


@pytest.fixture(scope="module")
def expert():
    actions, episodes = record_expert_actions(SPECS)
    assert all(e.success for e in episodes.values()), {k: e.error for k, e in episodes.items()}
    return actions, episodes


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
    assert stats.policy_rows > stats.policy_calls  # rows of both workers were batched into one call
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
    """Replays the expert, kills the worker of one episode mid-way, and records what the policy saw."""

    def __init__(self, actions, kill_key, kill_at=16):
        super().__init__(actions)
        self.kill_key, self.kill_at, self.killed = kill_key, kill_at, False
        self.seen: dict[str, list[float]] = {}

    def predict_action_chunk(self, views, instruction, proprio=None):
        assert proprio.shape == (len(instruction), 8)
        for row, ctx in enumerate(self._contexts):
            self.seen.setdefault(ctx.spec.key, []).append(float(views["wrist"][row].abs().sum()))
            if ctx.spec.key == self.kill_key and ctx.step >= self.kill_at and not self.killed:
                self.killed = True
                os.kill(ctx.worker_pid, signal.SIGKILL)
        return super().predict_action_chunk(views, instruction, proprio)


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
    r_kill = by_key[killed.key]
    assert not r_kill.success and "died" in r_kill.error and r_kill.steps >= 16
    r_bad = by_key[bad.key]
    assert not r_bad.success and "init_state" in r_bad.error
    r_black = by_key[blackout.key]
    assert r_black.success and r_black.error == ""  # replayed actions do not look at the views
    assert max(policy.seen[blackout.key]) == 0.0  # the policy saw a black wrist view
    assert min(policy.seen[killed.key]) > 0.0
    assert stats.restarts == 2
    assert len(load_results(path)) == 3
    # the failed episodes are recorded as finished: a rerun does not retry them, unless asked to
    assert run_episodes(policy, [killed, bad], num_workers=1, results_path=path)[0].error == r_kill.error
    policy.killed = True  # do not kill again
    again = run_episodes(policy, [killed], num_workers=1, results_path=path, retry_errors=True)
    assert again[0].success and again[0].error == ""
    assert len(load_results(path)) == 4 and load_results(path)[-1].key == killed.key


def test_gymnasium_env_interface_and_video(tmp_path):
    import gymnasium as gym
    import imageio.v2 as imageio

    from lightning_vrob.sim.rollout import _write_video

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
    path = _write_video(str(tmp_path / "v" / "ep.mp4"), frames, fps=20)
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

    from lightning_vrob.sim.rollout import _call_policy

    views = {"third": torch.zeros(2, 3, 8, 8), "wrist": torch.zeros(2, 3, 8, 8)}
    ok = _call_policy(_ConstPolicy(torch.zeros(2, 8, 7)), views, ["a", "b"], torch.zeros(2, 8), 2)
    assert ok.shape == (2, 8, 7) and ok.dtype == np.float64
    for bad in (np.zeros((2, 8, 6)), np.zeros((3, 8, 7)), np.full((2, 8, 7), np.nan)):
        with pytest.raises(ValueError, match="predict_action_chunk"):
            _call_policy(_ConstPolicy(bad), views, ["a", "b"], torch.zeros(2, 8), 2)
