"""View-frustum culling before ``mjv_updateScene``: which geoms it hides, when it refuses, and same pixels."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from lightning_vrob.sim._render import hidden_geoms, out_of_view_geoms  # noqa: E402

# A fixed camera at the origin looking down -z (MuJoCo's camera convention), fovy 60 deg: the view pyramid's side
# planes are |x|, |y| <= depth * tan(30 deg) = 0.577 * depth.
_SCENE = """
<mujoco>
  <visual><global offwidth="64" offheight="64"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" castshadow="{shadow}"/>
    <camera name="cam" pos="0 0 0" fovy="60"/>
    <geom name="floor" type="plane" size="5 5 0.1" pos="0 0 -6"/>
    <geom name="ahead" type="sphere" size="0.3" pos="0 0 -3" rgba="1 0 0 1"/>
    <geom name="behind" type="sphere" size="0.3" pos="0 0 3" rgba="0 1 0 1"/>
    <geom name="far_right" type="sphere" size="0.3" pos="4 0 -2" rgba="0 0 1 1"/>
    <geom name="above" type="box" size="0.2 0.2 0.2" pos="0 3 -2" rgba="1 1 0 1"/>
    <geom name="edge" type="sphere" size="0.3" pos="1.35 0 -2" rgba="1 0 1 1"/>
  </worldbody>
</mujoco>
"""


def _model(shadow: bool = False):
    m = mujoco.MjModel.from_xml_string(_SCENE.format(shadow="true" if shadow else "false"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _names(m, mask):
    return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in np.flatnonzero(mask)}


def test_hides_only_geoms_wholly_outside_the_view_pyramid():
    m, d = _model()
    mask = out_of_view_geoms(m, d, 0)
    assert mask is not None and mask.shape == (m.ngeom,)
    # "edge": centre 1.35 at depth 2 is outside |x| <= 1.155, but the sphere reaches into the view: kept
    assert _names(m, mask) == {"behind", "far_right", "above"}
    # a wider viewport widens the horizontal planes only
    assert _names(m, out_of_view_geoms(m, d, 0, aspect=3.0)) == {"behind", "above"}


def test_refuses_when_an_off_screen_geom_could_still_show():
    m, d = _model(shadow=True)
    assert out_of_view_geoms(m, d, 0) is None  # its shadow can fall into the view
    m, d = _model()
    scene = mujoco.MjvScene(m, maxgeom=20)
    scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1
    assert out_of_view_geoms(m, d, 0, scene=scene) is None  # it can show in a mirror
    scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    assert out_of_view_geoms(m, d, 0, scene=scene) is not None
    m.cam_sensorsize[0] = [0.01, 0.01]  # an intrinsics camera: not the pin-hole frustum assumed
    assert out_of_view_geoms(m, d, 0) is None
    with pytest.raises(ValueError, match="camera_id"):
        out_of_view_geoms(m, d, 3)


def test_hidden_geoms_moves_to_an_unshown_group_and_restores_on_error():
    m, d = _model()
    groups = m.geom_group.copy()
    mask = out_of_view_geoms(m, d, 0)
    shown = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)
    with pytest.raises(RuntimeError, match="boom"), hidden_geoms(m, mask, shown):
        assert set(m.geom_group[mask]) == {3} and np.array_equal(m.geom_group[~mask], groups[~mask])
        raise RuntimeError("boom")
    assert np.array_equal(m.geom_group, groups)
    with hidden_geoms(m, mask, np.ones(6, dtype=np.uint8)):  # every group shown: nothing to move them to
        assert np.array_equal(m.geom_group, groups)
    with hidden_geoms(m, None, shown):
        assert np.array_equal(m.geom_group, groups)


@pytest.mark.sim
def test_same_pixels_with_and_without_culling_in_a_libero_scene():
    pytest.importorskip("libero.libero.envs")
    from lightning_vrob.sim.envs import make_env

    env = make_env("libero_spatial", 0, image_size=64)
    try:
        env.reset(30)
        rng = np.random.default_rng(0)
        rc = env.render_context
        for _ in range(3):
            for _ in range(5):
                env.step(rng.uniform(-1, 1, 7))
            env.frustum_cull = False
            plain = env.render()
            env.frustum_cull = True
            culled = env.render()
            for view in plain:
                assert np.array_equal(plain[view], culled[view]), view
        # the test compares something: the wrist camera cannot see much of the scene
        mask = out_of_view_geoms(rc.model, rc.data, env._camera_ids["wrist"], scene=rc.scn)
        assert mask is not None and int(mask.sum()) > 10
    finally:
        env.close()
