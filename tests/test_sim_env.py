"""LIBERO env adapter: task table, fixed init states, upright non-stale frames, proprio, shifts, validation."""

from __future__ import annotations

import gc
import time

import numpy as np
import pytest

pytest.importorskip("libero.libero.envs")

from lightning_vrob.sim import envs as sim_envs  # noqa: E402
from lightning_vrob.sim._mujoco import quat_xyzw_to_axis_angle  # noqa: E402
from lightning_vrob.sim.envs import SUITE_MAX_STEPS, make_env, task_info  # noqa: E402

pytestmark = pytest.mark.sim

MOVE_DOWN = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def env():
    e = make_env("libero_object", 0, image_size=96)
    yield e
    e.close()


def test_task_table_and_instruction_from_bddl():
    info = task_info("libero_object", 0)
    assert info.name == "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    # the BDDL :language field ("Pick the ..."), not the task name ("pick up the ...")
    assert info.instruction == "pick the alphabet soup and place it in the basket"
    assert info.num_init_states == 50
    assert [SUITE_MAX_STEPS[s] for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] == [
        220, 280, 300, 520,
    ]  # fmt: skip
    assert task_info("libero_10", 0).max_steps == 520


def test_render_both_views_upright_and_nonconstant(env):
    env.reset(0)
    assert env.steps == 0 and not env.succeeded
    raw = env.render_raw()
    up = env.render()
    assert set(up) == {"third", "wrist"}
    for view in ("third", "wrist"):
        assert up[view].shape == (96, 96, 3) and up[view].dtype == np.uint8
        assert up[view].std() > 10, f"{view} frame is (nearly) constant"
        np.testing.assert_array_equal(up[view], raw[view][::-1, ::-1])
    # upright: the light wooden floor near the camera fills the bottom rows, the darker room and robot the top
    third = up["third"].astype(float)
    assert third[-24:].mean() > third[:24].mean() + 10


def test_consecutive_frames_differ_and_are_not_stale(env):
    env.reset(0)
    f0 = env.render()
    for _ in range(6):
        env.step(MOVE_DOWN)
    t0 = time.perf_counter()
    f1 = env.render()
    assert time.perf_counter() - t0 > 1e-3  # a stale context returns the old frame in ~0.1 ms
    assert np.abs(f1["wrist"].astype(int) - f0["wrist"]).mean() > 2.0
    assert np.abs(f1["third"].astype(int) - f0["third"]).mean() > 0.1


def test_no_stale_frames_after_another_env_is_garbage_collected():
    first = make_env("libero_object", 1, image_size=64)
    first.reset(0)
    first.render()
    second = make_env("libero_object", 2, image_size=64)
    second.reset(0)
    second.render()
    del first  # never closed: its render context is freed by the GC, which used to detach `second`'s context
    gc.collect()
    a = second.render()
    for _ in range(6):
        second.step(MOVE_DOWN)
    t0 = time.perf_counter()
    b = second.render()
    dt = time.perf_counter() - t0
    second.close()
    # without the guard the two renders came back ~0.4 ms each and identical (mean |diff| 0.04)
    assert dt > 1e-3
    assert np.abs(b["wrist"].astype(int) - a["wrist"]).mean() > 2.0


def test_fixed_init_states_and_wait_steps(env):
    obs_a = env.reset(3)
    state_a = env.get_state()
    env.reset(4)
    obs_b = env.reset(3)
    np.testing.assert_allclose(env.get_state(), state_a)
    np.testing.assert_allclose(obs_a["robot0_eef_pos"], obs_b["robot0_eef_pos"])
    # the 10 no-op wait steps ran: sim time advanced 10 control steps past the init state
    init_time = env.init_states[3][0]
    assert env.get_state()[0] == pytest.approx(init_time + 10 * 0.05, abs=1e-6)


def test_episode_does_not_depend_on_what_the_env_ran_before(env):
    seq = [np.array([0.3 * np.sin(t), 0.2, -0.4, 0.0, 0.0, 0.1, 1.0 if t % 7 < 4 else -1.0]) for t in range(15)]

    def run(init):
        env.reset(init)
        for a in seq:
            env.step(a)
        return env.get_state()

    first = run(2)
    env.reset(5)
    for _ in range(5):
        env.step([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # leaves the gripper command closed, unlike a fresh env
    np.testing.assert_array_equal(run(2), first)


def test_hard_reset_rebuilds_and_starts_like_a_soft_reset(env):
    hard = make_env("libero_object", 0, image_size=96, hard_reset=True)
    try:
        hard.reset(2)
        model = hard.sim.model._model
        hard.step(MOVE_DOWN)
        hard.reset(2)
        assert hard.sim.model._model is not model  # LIBERO's protocol: a fresh model every episode
        env.reset(5)
        for _ in range(5):
            env.step([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        env.reset(2)  # soft, after another episode
        np.testing.assert_array_equal(env.get_state(), hard.get_state())
        a, b = env.render(), hard.render()
        for view in ("third", "wrist"):
            np.testing.assert_array_equal(a[view], b[view])
    finally:
        hard.close()
    with pytest.raises(ValueError, match="hard_reset: expected a bool, got 1"):
        make_env("libero_object", 0, hard_reset=1)


def test_proprio_layout(env):
    obs = env.reset(0)
    p = env.proprio()
    assert p.shape == (8,) and p.dtype == np.float32
    np.testing.assert_allclose(p[:3], obs["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(p[3:6], quat_xyzw_to_axis_angle(obs["robot0_eef_quat"]), atol=1e-5)
    np.testing.assert_allclose(p[6:], obs["robot0_gripper_qpos"], atol=1e-6)
    # axis-angle of a 180 degree rotation about x (gripper pointing down) has norm pi
    assert np.linalg.norm(quat_xyzw_to_axis_angle(np.array([1.0, 0.0, 0.0, 0.0]))) == pytest.approx(np.pi)


class _DummyShift:
    """Narrows the agentview field of view, inverts the third image, and rewrites the instruction."""

    def __init__(self):
        self.calls = 0

    def after_reset(self, env, rng):
        self.calls += 1
        cam = env.sim.model.camera_name2id("agentview")
        env.sim.model.cam_fovy[cam] = 20.0
        assert isinstance(rng, np.random.Generator)

    def transform_obs(self, obs):
        out = dict(obs)
        out["third"] = 255 - obs["third"]
        return out

    def transform_instruction(self, text):
        return text.upper()


def test_shift_hooks_and_model_restored_next_episode(env):
    cam = env.sim.model.camera_name2id("agentview")
    fovy = float(env.sim.model.cam_fovy[cam])
    env.reset(0)
    clean = env.render()
    shift = _DummyShift()
    env.reset(0, shift=shift)
    assert shift.calls == 1
    assert env.instruction == env.info.instruction.upper()
    assert float(env.sim.model.cam_fovy[cam]) == 20.0
    shifted = env.render()
    np.testing.assert_array_equal(shifted["wrist"], clean["wrist"])  # the wrist camera is untouched
    assert np.abs(shifted["third"].astype(int) - clean["third"]).mean() > 20
    env.reset(0)  # the next clean episode gets the original model back
    assert float(env.sim.model.cam_fovy[cam]) == fovy
    assert env.instruction == env.info.instruction
    np.testing.assert_array_equal(env.render()["third"], clean["third"])


def test_real_camera_shift_touches_only_third(env):
    shifts = pytest.importorskip("lightning_vrob.sim.shifts")
    env.reset(0)
    clean = env.render()
    env.reset(0, shift=shifts.make_shift("camera", 3, seed=0), seed=0)
    moved = env.render()
    assert np.abs(moved["third"].astype(int) - clean["third"]).mean() > 2.0
    np.testing.assert_array_equal(moved["wrist"], clean["wrist"])
    env.reset(0)
    np.testing.assert_array_equal(env.render()["third"], clean["third"])


def test_validation_errors(env):
    with pytest.raises(ValueError, match="action"):
        env.step([0.0, 0.0])
    with pytest.raises(ValueError, match="init_state"):
        env.reset(50)
    with pytest.raises(ValueError, match="views"):
        env.render(("side",))
    with pytest.raises(ValueError, match="suite"):
        make_env("libero_nope", 0)
    with pytest.raises(ValueError, match="task_id"):
        task_info("libero_object", 10)
    with pytest.raises(ValueError, match="image_size"):
        sim_envs.SimEnv(lambda: None, task_info("libero_object", 0), image_size=0)


def test_mujoco_gl_is_headless():
    import os

    assert os.environ.get("MUJOCO_GL") in ("egl", "osmesa")


def test_plain_robosuite_task_through_the_same_adapter():
    from lightning_vrob.sim.envs import SimEnv, TaskInfo, register_suite

    env = SimEnv.from_robosuite("Lift", image_size=64, max_steps=30)
    try:
        env.reset(3)  # for plain robosuite tasks the init state is the placement seed
        a = env.get_state()
        frames = env.render()
        assert frames["third"].shape == (64, 64, 3) and frames["wrist"].std() > 5
        env.reset(4)
        assert not np.allclose(env.get_state(), a)
        env.reset(3)
        np.testing.assert_allclose(env.get_state(), a)
        assert env.proprio().shape == (8,) and env.instruction == "lift the red cube"
    finally:
        env.close()
    info = TaskInfo("test_lift", 0, "Lift", "lift the red cube", "", 0, 30)
    register_suite(
        "test_lift",
        lambda task_id, **kw: SimEnv.from_robosuite("Lift", image_size=kw["image_size"]),
        num_tasks=1,
        describe=lambda task_id: info,
    )
    assert task_info("test_lift", 0) == info
    with pytest.raises(ValueError, match="env_name"):
        SimEnv.from_robosuite("NoSuchTask")
