"""The simulator's two exact speed-ups, each off and on side by side in one process: frustum culling of frames
(``SimEnv.frustum_cull``) and one ``mj_forward`` per physics substep (``SimEnv.single_forward``).

Usage: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/sim_speedups.py [--suite libero_spatial --tasks 0 1 2 3
--repeats 5 --image-size 128]``. For each task: one env reset to init state 30; each round (alternating which
setting goes first) times, with both speed-ups off and then on, 8 control steps of random actions and one render of
both views -- the rollout's pattern with the full 8-step chunk -- and checks that states and frames are identical.
Prints per task the medians (ms) of the steps, the frames and their sum, with the off/on ratios, and the mesh faces
drawn per frame set without and with culling.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def _mesh_faces(model, hidden) -> int:
    import mujoco

    m = getattr(model, "_model", model)
    mesh = (m.geom_type == mujoco.mjtGeom.mjGEOM_MESH) & (m.geom_group == 1)
    if hidden is not None:
        mesh &= ~hidden
    return int(m.mesh_facenum[m.geom_dataid[mesh]].sum())


def _round(env, fast: bool, seed: int) -> tuple[float, float, np.ndarray, dict[str, np.ndarray]]:
    env.frustum_cull = env.single_forward = fast
    env.reset(30)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for _ in range(8):
        env.step(rng.uniform(-1, 1, 7))
    t1 = time.perf_counter()
    frames = env.render()
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, np.concatenate([env.sim.data.qpos, env.sim.data.qvel]), frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--image-size", type=int, default=128)
    a = p.parse_args(argv)
    if a.repeats < 1:
        raise SystemExit(f"--repeats: expected >= 1, got {a.repeats}")

    from lightning_vrob.sim._render import out_of_view_geoms
    from lightning_vrob.sim.envs import make_env

    rows = []
    for task in a.tasks:
        env = make_env(a.suite, task, image_size=a.image_size)
        times: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
        _round(env, True, 0)  # warm-up
        for r in range(a.repeats):
            got = {}
            for fast in (False, True) if r % 2 == 0 else (True, False):
                step_s, render_s, state, frames = _round(env, fast, r)
                times[fast].append((step_s, render_s))
                got[fast] = (state, frames)
            if not np.array_equal(got[False][0], got[True][0]):
                raise SystemExit(f"task {task} round {r}: states differ with the speed-ups")
            for view, img in got[False][1].items():
                if not np.array_equal(img, got[True][1][view]):
                    raise SystemExit(f"task {task} round {r} view {view}: frames differ with the speed-ups")
        rc = env.render_context
        faces_on = sum(
            _mesh_faces(rc.model, out_of_view_geoms(rc.model, rc.data, cid, scene=rc.scn))
            for cid in env._camera_ids.values()
        )
        faces_off = len(env.cameras) * _mesh_faces(rc.model, None)
        med = {f: [statistics.median(x[i] for x in times[f]) for i in (0, 1)] for f in (False, True)}
        rows.append((task, med[False], med[True], faces_off, faces_on))
        del rc  # no reference to the render context may outlive the env (it is freed in env.close())
        env.close()
    print(f"{a.suite} at {a.image_size} px: 8 steps + 1 frame of each view, median of {a.repeats} rounds (ms);")
    print("states and frames identical in every round")
    head = f"{'task':>4} {'steps off':>9} {'on':>6} {'ratio':>5} {'frames off':>10} {'on':>6} {'ratio':>5}"
    print(head + f" {'sum ratio':>9} {'faces off':>9} {'on':>7}")
    for task, off, on, f_off, f_on in rows:
        print(
            f"{task:>4} {1e3 * off[0]:9.0f} {1e3 * on[0]:6.0f} {off[0] / on[0]:5.2f} {1e3 * off[1]:10.0f} "
            f"{1e3 * on[1]:6.0f} {off[1] / on[1]:5.2f} {sum(off) / sum(on):9.2f} {f_off:>9} {f_on:>7}"
        )
    tot_off = sum(sum(r[1]) for r in rows)
    tot_on = sum(sum(r[2]) for r in rows)
    print(f"all tasks: {1e3 * tot_off:.0f} ms -> {1e3 * tot_on:.0f} ms, ratio {tot_off / tot_on:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
