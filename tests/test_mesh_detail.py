"""Level of detail for visual meshes (``sim._lod``, ``SimEnv(mesh_detail=...)``): fewer faces drawn, physics and
collision geometry unchanged bit for bit, the detail recorded and checked, the cache keyed by mesh and budget."""

from __future__ import annotations

import numpy as np
import pytest

from lightning_vrob.sim._lod import mesh_detail_tag, parse_mesh_detail


def test_parse_and_tag_round_trip():
    assert parse_mesh_detail(None) is None and parse_mesh_detail("full") is None
    assert parse_mesh_detail(1000) == 1000 and parse_mesh_detail(np.int64(64)) == 64
    assert parse_mesh_detail("faces<=500") == 500
    assert mesh_detail_tag(None) == "full" and mesh_detail_tag(1000) == "faces<=1000"
    assert parse_mesh_detail(mesh_detail_tag(250)) == 250


@pytest.mark.parametrize("bad", [0, 15, -3, 2.5, "half", True, "faces<=x"])
def test_bad_detail_names_the_argument(bad):
    with pytest.raises(ValueError, match=r"mesh_detail: expected 'full' or a face budget"):
        parse_mesh_detail(bad)


# ------------------------------------------------------------------------------------------- with MuJoCo only
mujoco = pytest.importorskip("mujoco")
pytest.importorskip("fast_simplification")

_SPHERE_XML = """
<mujoco>
  <asset>
    <mesh name="ball" vertex="{verts}" face="{faces}"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="cam" pos="0 -0.6 0.3" xyaxes="1 0 0 0 0.5 1"/>
    <geom type="plane" size="1 1 0.1" rgba=".8 .8 .8 1"/>
    <body name="ball" pos="0 0 0.2">
      <freejoint/>
      <geom name="visual" type="mesh" mesh="ball" contype="0" conaffinity="0" rgba="0.2 0.4 0.9 1"/>
      <geom name="shared" type="mesh" mesh="ball" pos="0.3 0 0" rgba="0.9 0.4 0.2 1"/>
      <geom name="collision" type="sphere" size="0.1" group="3"/>
    </body>
    <body name="other" pos="-0.3 0 0.2">
      <freejoint/>
      <geom name="visual_only" type="mesh" mesh="ball2" contype="0" conaffinity="0"/>
      <geom type="box" size="0.05 0.05 0.05" group="3"/>
    </body>
  </worldbody>
</mujoco>
"""


def _uv_sphere(n: int, radius: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    v = radius * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    idx = np.arange(n * 2 * n).reshape(n, 2 * n)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    f = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    return v, f


def _model() -> mujoco.MjModel:
    v, f = _uv_sphere(40)
    xml = _SPHERE_XML.format(verts=" ".join(map(str, v.ravel())), faces=" ".join(map(str, f.ravel())))
    v2, f2 = _uv_sphere(30, 0.06)
    xml = xml.replace(
        "</asset>",
        f'<mesh name="ball2" vertex="{" ".join(map(str, v2.ravel()))}" face="{" ".join(map(str, f2.ravel()))}"/>'
        "</asset>",
    )
    return mujoco.MjModel.from_xml_string(xml)


def _physics_fields(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    names = ["body_mass", "body_inertia", "body_ipos", "body_iquat", "geom_size", "geom_rbound", "geom_aabb"]
    names += ["mesh_graph", "mesh_polyvert", "mesh_polynormal"]
    return {n: getattr(m, n).copy() for n in names}


def _trajectory(m: mujoco.MjModel, steps: int = 300) -> np.ndarray:
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(steps):
        d.qfrc_applied[:] = rng.normal(0, 0.5, m.nv)
        mujoco.mj_step(m, d)
        out.append(np.concatenate([d.qpos, d.qvel]))
    return np.stack(out)


def test_reduces_only_visual_meshes_and_keeps_physics_bit_for_bit(tmp_path):
    from lightning_vrob.sim._lod import reduce_visual_meshes

    full, lod = _model(), _model()
    ball = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_MESH, "ball")
    ball2 = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_MESH, "ball2")
    before = _physics_fields(full)
    report = reduce_visual_meshes(lod, 200, cache_dir=tmp_path)
    # the mesh a colliding geom also uses keeps every face; the visual-only one is cut to the budget
    assert report.shared == ["ball"] and report.reduced == ["ball2"]
    assert lod.mesh_facenum[ball] == full.mesh_facenum[ball]
    va, vn = full.mesh_vertadr[ball], full.mesh_vertnum[ball]
    assert np.array_equal(lod.mesh_vert[va : va + vn], full.mesh_vert[va : va + vn])
    assert 100 <= lod.mesh_facenum[ball2] <= 200 < full.mesh_facenum[ball2]
    assert report.faces_after < report.faces_before
    fa, n = lod.mesh_faceadr[ball2], lod.mesh_facenum[ball2]
    assert lod.mesh_face[fa : fa + n].max() < lod.mesh_vertnum[ball2]  # indices stay inside the mesh
    for name, value in _physics_fields(lod).items():
        assert np.array_equal(value, before[name]), name
    assert np.array_equal(_trajectory(full), _trajectory(lod))


def test_cache_is_keyed_by_mesh_and_budget(tmp_path):
    from lightning_vrob.sim._lod import reduce_visual_meshes

    r1 = reduce_visual_meshes(_model(), 200, cache_dir=tmp_path)
    assert r1.cache_hits == 0 and len(list(tmp_path.glob("*.npz"))) == 1
    r2 = reduce_visual_meshes(_model(), 200, cache_dir=tmp_path)  # same mesh, same budget: read back
    assert r2.cache_hits == 1 and r2.faces_after == r1.faces_after
    r3 = reduce_visual_meshes(_model(), 120, cache_dir=tmp_path)  # a changed budget never reuses old faces
    assert r3.cache_hits == 0 and r3.faces_after < r1.faces_after
    assert len(list(tmp_path.glob("*.npz"))) == 2
    # a damaged entry is recomputed, not trusted
    for p in tmp_path.glob("*.npz"):
        p.write_bytes(b"not an npz")
    r4 = reduce_visual_meshes(_model(), 200, cache_dir=tmp_path)
    assert r4.cache_hits == 0 and r4.faces_after == r1.faces_after


def test_reduced_mesh_renders_close_to_the_full_one(tmp_path):
    from lightning_vrob.sim._lod import reduce_visual_meshes

    def frame(m):
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        with mujoco.Renderer(m, 64, 64) as r:
            r.update_scene(d, camera="cam")
            return r.render().astype(int)

    try:
        full = frame(_model())
    except Exception as err:  # noqa: BLE001 - no GL platform on this machine
        pytest.skip(f"no offscreen rendering here: {err}")
    m = _model()
    reduce_visual_meshes(m, 200, cache_dir=tmp_path)
    diff = np.abs(frame(m) - full)
    assert 0 < diff.mean() < 2.0  # changed (the faces were cut) but barely


# ------------------------------------------------------------------------------------------- on a LIBERO scene
@pytest.mark.sim
def test_libero_scene_same_trajectories_fewer_faces():
    pytest.importorskip("libero.libero.envs")
    from lightning_vrob.sim.envs import make_env

    states = {}
    for detail in ("full", 500):
        env = make_env("libero_spatial", 0, image_size=32, mesh_detail=detail)
        try:
            assert env.mesh_detail == mesh_detail_tag(detail)
            m = env.sim.model._model
            if detail == "full":
                assert env.mesh_report is None
                full_faces = int(m.mesh_facenum.sum())
            else:
                assert env.mesh_report.reduced and not env.mesh_report.shared
                assert int(m.mesh_facenum.sum()) < full_faces / 3
            env.reset(30)
            rng = np.random.default_rng(0)
            traj = []
            for _ in range(40):
                env.step(rng.uniform(-1, 1, 7))
                traj.append(env.get_state())
            frames = env.render()
            assert frames["third"].shape == (32, 32, 3)
            states[detail] = np.stack(traj)
        finally:
            env.close()
    assert np.array_equal(states["full"], states[500])


@pytest.mark.sim
def test_detail_settable_after_construction_and_back_to_full():
    pytest.importorskip("libero.libero.envs")
    from lightning_vrob.sim.envs import make_env

    env = make_env("libero_spatial", 0, image_size=32)
    try:
        full_faces = int(env.sim.model._model.mesh_facenum.sum())
        env.mesh_detail = 1000
        assert env.mesh_detail == "faces<=1000" and int(env.sim.model._model.mesh_facenum.sum()) < full_faces
        env.mesh_detail = "full"  # only a rebuild has the authored faces back
        assert env.mesh_detail == "full" and int(env.sim.model._model.mesh_facenum.sum()) == full_faces
        with pytest.raises(ValueError, match="mesh_detail"):
            env.mesh_detail = 3
    finally:
        env.close()
