"""One forward computation per physics substep (``sim._physics``): the same states and frames, a third of the
forward computations."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero.libero.envs")

import mujoco  # noqa: E402

from lightning_vrob.sim.envs import make_env  # noqa: E402
from lightning_vrob.sim.shifts import make_shift  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env():
    e = make_env("libero_spatial", 0, image_size=48)
    yield e
    e.close()


@pytest.fixture
def calls(monkeypatch):
    """Counts ``mujoco.mj_forward`` / ``mj_step`` / ``mj_step1`` / ``mj_step2`` calls (robosuite's ``MjSim`` and
    ``sim._physics`` look them up at call time)."""
    counts = dict.fromkeys(("mj_forward", "mj_step", "mj_step1", "mj_step2"), 0)
    for name in counts:
        original = getattr(mujoco, name)

        def counting(*args, _name=name, _original=original):
            counts[_name] += 1
            return _original(*args)

        monkeypatch.setattr(mujoco, name, counting)
    return counts


def _rollout(env, single_forward: bool, shift=None):
    env.single_forward = single_forward
    env.reset(30, seed=3, shift=shift)
    rng = np.random.default_rng(0)
    states = []
    for _ in range(12):
        env.step(rng.uniform(-1, 1, 7))
        states.append(np.concatenate([env.sim.data.qpos, env.sim.data.qvel]))
    return np.stack(states), env.render()


@pytest.mark.parametrize("axis", [None, "robot", "layout"])
def test_states_and_frames_are_identical_with_one_forward(env, axis):
    make = (lambda: None) if axis is None else (lambda: make_shift(axis, severity=3, seed=1))
    plain_states, plain_frames = _rollout(env, False, make())
    fast_states, fast_frames = _rollout(env, True, make())
    assert np.array_equal(plain_states, fast_states)
    for view in plain_frames:
        assert np.array_equal(plain_frames[view], fast_frames[view]), view


def test_one_forward_computation_per_substep_and_plain_robosuite_outside_the_step(env, calls):
    substeps = int(round(env.raw_env.control_timestep / env.raw_env.model_timestep))
    env.reset(30)
    per_step = {}
    for single in (False, True):
        env.single_forward = single
        before = dict(calls)
        env.step(np.zeros(7))
        per_step[single] = {k: v - before[k] for k, v in calls.items() if v - before[k]}
    # plain: the loop's forward, the controller's forward and mj_step (a third forward inside) per substep
    assert per_step == {
        False: {"mj_forward": 2 * substeps, "mj_step": substeps},
        True: {"mj_step1": substeps, "mj_step2": substeps},
    }
    # outside a step the controller is robosuite's own: a pending update forwards
    controller = env.raw_env.robots[0].controller
    assert getattr(env.sim, "_vrob_forward_state", None) is None
    assert "forward" not in vars(env.sim) and "step" not in vars(env.sim)  # the step's wrappers are gone
    controller.new_update = True
    before = calls["mj_forward"]
    controller.update()
    assert calls["mj_forward"] == before + 1


def test_a_state_edited_inside_the_step_falls_back_to_the_full_step(env, calls, monkeypatch):
    """Code between the loop's forward and ``sim.step`` that moves the state: ``mj_step1``'s results are stale, so
    the step is robosuite's full ``mj_step`` (and the result equals the plain path's)."""
    raw = env.raw_env
    original = type(raw)._pre_action

    def nudging(self, action, policy_step=False):
        self.sim.data.qvel[0] += 1e-3
        return original(self, action, policy_step)

    monkeypatch.setattr(type(raw), "_pre_action", nudging)
    results = {}
    for single in (False, True):
        env.single_forward = single
        env.reset(30, seed=3)
        before = dict(calls)
        env.step(np.full(7, 0.3))
        results[single] = np.concatenate([env.sim.data.qpos, env.sim.data.qvel])
        if single:
            assert calls["mj_step2"] == before["mj_step2"] and calls["mj_step"] > before["mj_step"]
    assert np.array_equal(results[False], results[True])
