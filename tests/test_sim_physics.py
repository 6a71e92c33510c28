"""One mj_forward per physics substep (``sim._physics``): the same states and frames, half the forwards."""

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
def forwards(monkeypatch):
    """Counts ``mujoco.mj_forward`` calls (robosuite's ``MjSim.forward`` looks it up at call time)."""
    calls = [0]
    original = mujoco.mj_forward

    def counting(*args):
        calls[0] += 1
        return original(*args)

    monkeypatch.setattr(mujoco, "mj_forward", counting)
    return calls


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


def test_half_the_forwards_and_plain_robosuite_outside_the_step(env, forwards):
    substeps = int(round(env.raw_env.control_timestep / env.raw_env.model_timestep))
    env.reset(30)
    per_step = {}
    for single in (False, True):
        env.single_forward = single
        before = forwards[0]
        env.step(np.zeros(7))
        per_step[single] = forwards[0] - before
    assert per_step == {False: 2 * substeps, True: substeps}
    # outside a step the controller is robosuite's own: a pending update forwards
    controller = env.raw_env.robots[0].controller
    assert getattr(env.sim, "_vrob_forward_state", None) is None
    controller.new_update = True
    before = forwards[0]
    controller.update()
    assert forwards[0] == before + 1
