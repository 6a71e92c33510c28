"""Frame render time with and without view-frustum culling (``SimEnv.frustum_cull``), side by side in one process.

Usage: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/render_cull.py [--suite libero_spatial --tasks 0 1 2 3
--repeats 7 --image-size 128]``. For each task: one env, reset to init state 30, a few random steps between
measurements; each round renders both views with culling off and on (alternating which goes first) and checks the
frames are identical. Prints per task and view the median ms of each and their ratio, and the faces MuJoCo had to
draw (mesh faces of shown geoms) with and without culling.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def _mesh_faces(model, hidden) -> int:
    import mujoco

    m = getattr(model, "_model", model)
    shown = np.asarray(m.geom_group) < 3 if hidden is None else ~hidden
    mesh = (m.geom_type == mujoco.mjtGeom.mjGEOM_MESH) & (m.geom_group == 1) & shown
    return int(m.mesh_facenum[m.geom_dataid[mesh]].sum())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--image-size", type=int, default=128)
    a = p.parse_args(argv)
    if a.repeats < 1:
        raise SystemExit(f"--repeats: expected >= 1, got {a.repeats}")

    from lightning_vrob.sim._render import out_of_view_geoms
    from lightning_vrob.sim.envs import make_env

    rows = []
    for task in a.tasks:
        env = make_env(a.suite, task, image_size=a.image_size)
        env.reset(30)
        rng = np.random.default_rng(task)
        times: dict[tuple[str, bool], list[float]] = {}
        env.render()  # warm-up
        for r in range(a.repeats):
            for _ in range(3):
                env.step(rng.uniform(-1, 1, 7))
            frames = {}
            for cull in (False, True) if r % 2 == 0 else (True, False):
                env.frustum_cull = cull
                for view in env.cameras:
                    t0 = time.perf_counter()
                    frames[view, cull] = env.render([view])[view]
                    times.setdefault((view, cull), []).append(time.perf_counter() - t0)
            for view in env.cameras:
                if not np.array_equal(frames[view, False], frames[view, True]):
                    raise SystemExit(f"task {task} view {view}: frames differ with culling (round {r})")
        rc = env.render_context
        for view in env.cameras:
            off, on = (statistics.median(times[view, c]) for c in (False, True))
            hidden = out_of_view_geoms(rc.model, rc.data, env._camera_ids[view], scene=rc.scn)
            rows.append((task, view, off, on, _mesh_faces(rc.model, None), _mesh_faces(rc.model, hidden)))
        env.close()
    print(f"{a.suite} at {a.image_size} px, median of {a.repeats} renders per cell; frames identical in every round")
    print(f"{'task':>4} {'view':>6} {'off ms':>8} {'on ms':>8} {'off/on':>7} {'faces off':>10} {'faces on':>9}")
    for task, view, off, on, f_off, f_on in rows:
        print(f"{task:>4} {view:>6} {1e3 * off:8.1f} {1e3 * on:8.1f} {off / on:7.2f} {f_off:>10} {f_on:>9}")
    tot_off = sum(r[2] for r in rows)
    tot_on = sum(r[3] for r in rows)
    print(f"all views: {1e3 * tot_off:.0f} ms -> {1e3 * tot_on:.0f} ms per set of frames, ratio {tot_off / tot_on:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
