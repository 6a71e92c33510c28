"""Where a LIBERO control step's time goes, from MuJoCo's own timers: collision, constraint solving, integration, and
what robosuite's Python (the OSC controller, observables) adds around them.

Usage: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/physics_profile.py [--suite libero_spatial --task 0
--init-state 30 --steps 80]``. Steps the env (``SimEnv``, no rendering) with random actions from one init state and
prints, per control step (25 physics substeps at 500 Hz): the wall time, MuJoCo's ``mjData.timer`` totals per stage
(``mj_step`` = forward + integration; forward's position stage split into kinematics-side work and collision;
constraint = building and solving contacts) and the remainder outside MuJoCo (robosuite's controller, gripper,
observables, the adapter). A profile, not a benchmark of a change.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

STAGES = (
    "STEP",
    "FORWARD",
    "POSITION",
    "POS_INERTIA",
    "POS_KINEMATICS",
    "POS_COLLISION",
    "POS_MAKE",
    "POS_PROJECT",
    "COL_BROAD",
    "COL_NARROW",
    "VELOCITY",
    "ACTUATION",
    "CONSTRAINT",
    "ADVANCE",
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init-state", type=int, default=30)
    p.add_argument("--steps", type=int, default=80)
    a = p.parse_args(argv)
    if a.steps < 1:
        raise SystemExit(f"--steps: expected >= 1, got {a.steps}")
    import mujoco

    from lightning_vrob.sim.envs import make_env

    env = make_env(a.suite, a.task, render=False)
    try:
        env.reset(a.init_state)
        m, d = env.sim.model._model, env.sim.data._data
        rng = np.random.default_rng(0)
        for t in d.timer:  # start from zero after the reset's wait steps
            t.duration, t.number = 0.0, 0
        t0 = time.perf_counter()
        for _ in range(a.steps):
            env.step(rng.uniform(-1, 1, 7))
        wall_ms = (time.perf_counter() - t0) * 1e3 / a.steps
        ms = {s: d.timer[getattr(mujoco.mjtTimer, f"mjTIMER_{s}")].duration * 1e3 / a.steps for s in STAGES}
        calls = {s: d.timer[getattr(mujoco.mjtTimer, f"mjTIMER_{s}")].number / a.steps for s in STAGES}
        print(f"{a.suite} task {a.task} init {a.init_state}: {wall_ms:.2f} ms per control step ({a.steps} steps)")
        print(f"  nbody {m.nbody}, ngeom {m.ngeom}, nv {m.nv}, mean contacts {d.ncon}, substeps "
              f"{round(env.raw_env.control_timestep / env.raw_env.model_timestep)}")  # fmt: skip
        for s in STAGES:
            print(f"  {s:<15} {ms[s]:7.2f} ms  ({calls[s]:.0f} calls per control step)")
        # with SimEnv.single_forward the substeps are mj_step1 + mj_step2 (no STEP/FORWARD timer): sum the stages
        mujoco_ms = sum(ms[s] for s in ("POSITION", "VELOCITY", "ACTUATION", "CONSTRAINT", "ADVANCE"))
        print(f"  MuJoCo stages in all: {mujoco_ms:.2f} ms; outside them (robosuite's controller and observables, the "
              f"adapter, untimed MuJoCo calls): {wall_ms - mujoco_ms:.2f} ms")  # fmt: skip
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
