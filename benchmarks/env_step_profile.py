"""Where one LIBERO env step spends its time (cProfile), to aim the next rollout speed-up.

Usage: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/env_step_profile.py [--suite libero_spatial --task 0
--init-state 30 --steps 60]``. Steps the env with zero actions from one init state and prints ms per step, then the
time inside MuJoCo's ``mj_forward`` / ``mj_step`` per call site. With ``--plain`` (``SimEnv.single_forward`` off)
robosuite's ``base.step`` and the OSC controller's update both call ``sim.forward()`` each physics substep; by
default the controller's repeat is skipped (``sim._physics``). A profile, not a benchmark of a change: the
side-by-side ratio is ``benchmarks/sim_speedups.py``'s.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init-state", type=int, default=30)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--plain", action="store_true", help="robosuite's own step (both forwards of each substep)")
    a = p.parse_args(argv)
    if a.steps < 1:
        raise SystemExit(f"--steps: expected >= 1, got {a.steps}")

    from lightning_vrob.sim.envs import make_env

    env = make_env(a.suite, a.task, image_size=a.image_size)
    env.single_forward = not a.plain
    env.reset(a.init_state)
    action = np.zeros(7, dtype=np.float32)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(a.steps):
        env.step(action)
    prof.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof)
    total = sum(v[3] for k, v in stats.stats.items() if k[2] == "step" and k[0].endswith("sim/envs.py")) or wall
    print(f"{a.suite} task {a.task} init {a.init_state}: {1000 * wall / a.steps:.1f} ms per step ({a.steps} steps)")
    for fn in ("mj_forward", "mj_step"):
        for key, (_cc, nc, tt, _ct, callers) in stats.stats.items():
            if key[2] != f"<built-in method mujoco._functions.{fn}>":
                continue
            print(f"  {fn}: {nc} calls, {1000 * tt / a.steps:.1f} ms per env step ({100 * tt / total:.0f} %)")
            for ck in callers:  # robosuite wraps each in a one-line method: report who called the wrapper
                for wk, wv in stats.stats[ck][4].items():
                    where = f"{wk[0].rsplit('site-packages/', 1)[-1]}:{wk[1]} {wk[2]}"
                    print(f"    via {ck[2]} from {where}: {wv[1]} calls, {1000 * wv[3] / a.steps:.1f} ms per env step")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
