"""Rollout throughput: a sequential batch-1 loop that renders every step vs :func:`run_episodes`.

Both sides run the same episodes with the same policy: the scripted expert's recorded action sequences replayed
in chunks of 8 (so every side executes exactly the same steps and the success counts must agree).

(a) sequential, batch 1, LIBERO-Plus evaluation style: one ``OffScreenRenderEnv`` per task with LIBERO's
    defaults (``hard_reset=True``, camera observations rendered at every ``env.step``, MSAA and reflections on),
    ``reset`` + ``set_init_state`` + 10 wait steps per episode, a batch-1 policy call whenever the action queue
    is empty.
(b) :func:`lightning_vrob.sim.rollout.run_episodes`: ``--workers`` subprocess envs, batched policy calls,
    rendering only where the policy looks (once per chunk), fast rendering, ``make_env``'s reset (soft unless
    ``--reset hard``).
(c) the floor for (b): the same steps and the same renders (once per chunk) replayed in ``--workers`` plain
    processes, no policy, no per-chunk IPC: pure sim + render time with the same parallelism.

Printed: episodes/s of (a) and (b), their ratio as ``speed-up N.Nx``, and (b)'s wall time over (c)'s.

Run::

    OMP_NUM_THREADS=1 python benchmarks/rollout.py --tasks 0-1 --inits 0-2 --workers 2
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import time
from collections.abc import Sequence

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _ids(spec: str) -> list[int]:
    from lightning_vrob.data.generate import parse_tasks

    return parse_tasks(spec)


def sequential_batch1(policy, specs, *, image_size: int, horizon: int) -> tuple[float, list[bool], int, int]:
    """(a): returns (wall seconds, successes, steps, renders)."""
    import torch
    from libero.libero.envs import OffScreenRenderEnv

    from lightning_vrob.sim._mujoco import quat_xyzw_to_axis_angle
    from lightning_vrob.sim.envs import NUM_WAIT_STEPS, WAIT_ACTION, libero_init_states, libero_task_info
    from lightning_vrob.sim.rollout import RolloutContext

    t0 = time.perf_counter()
    successes, total_steps, renders = [], 0, 0
    by_task: dict[tuple[str, int], list] = {}
    for s in specs:
        by_task.setdefault((s.suite, s.task_id), []).append(s)
    for (suite, task_id), group in by_task.items():
        info = libero_task_info(suite, task_id)
        inits = libero_init_states(suite, task_id)
        env = OffScreenRenderEnv(bddl_file_name=info.bddl_file, camera_heights=image_size, camera_widths=image_size)
        for spec in group:
            env.seed(spec.seed)
            env.reset()
            obs = env.set_init_state(inits[spec.init_state])
            for _ in range(NUM_WAIT_STEPS):
                obs, _, _, _ = env.step(WAIT_ACTION)
            renders += 2 * (1 + NUM_WAIT_STEPS)
            queue: list[np.ndarray] = []
            done, t = False, 0
            while t < info.max_steps and not done:
                if not queue:
                    views = {
                        "third": torch.from_numpy(obs["agentview_image"][::-1, ::-1].copy()),
                        "wrist": torch.from_numpy(obs["robot0_eye_in_hand_image"][::-1, ::-1].copy()),
                    }
                    views = {k: v.permute(2, 0, 1)[None].float() / 255.0 for k, v in views.items()}
                    proprio = torch.from_numpy(
                        np.concatenate(
                            [
                                obs["robot0_eef_pos"],
                                quat_xyzw_to_axis_angle(obs["robot0_eef_quat"]),
                                obs["robot0_gripper_qpos"],
                            ]
                        )[None]
                    ).float()
                    policy.set_rollout_context([RolloutContext(spec, t, 0, os.getpid())])
                    chunk = np.asarray(policy.predict_action_chunk(views, [info.instruction], proprio))[0]
                    queue = list(chunk[:horizon])
                obs, _, done, _ = env.step(queue.pop(0))
                renders += 2
                t += 1
            successes.append(bool(done))
            total_steps += t
        env.close()
        del env
    return time.perf_counter() - t0, successes, total_steps, renders


def _pure_task(args) -> tuple[int, int, float]:
    """(c) for one task's episodes in this process: same steps, renders once per chunk, no policy."""
    suite, task_id, episodes, image_size, horizon = args
    from lightning_vrob.sim.envs import make_env

    env = make_env(suite, task_id, image_size=image_size)
    steps = renders = 0
    for init_state, seed, actions in episodes:
        env.reset(init_state, seed=seed)
        env.render(("third", "wrist"))
        renders += 2
        for t, a in enumerate(actions):
            _, ok = env.step(a)
            steps += 1
            if ok:
                break
            if (t + 1) % horizon == 0 and t + 1 < len(actions):
                env.render(("third", "wrist"))
                renders += 2
    env.close()
    return steps, renders, 0.0


def pure_sim_render(
    specs, actions, episodes_steps, *, image_size: int, horizon: int, workers: int
) -> tuple[float, int, int]:
    """(c): returns (wall seconds, steps, renders)."""
    by_task: dict[tuple[str, int], list] = {}
    for s in specs:
        n = episodes_steps[s.key]
        by_task.setdefault((s.suite, s.task_id), []).append((s.init_state, s.seed, actions[s.key][:n]))
    jobs = [(suite, tid, eps, image_size, horizon) for (suite, tid), eps in by_task.items()]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
        out = list(pool.imap_unordered(_pure_task, jobs, chunksize=1))
    wall = time.perf_counter() - t0
    return wall, sum(o[0] for o in out), sum(o[1] for o in out)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default="0-1", help="task ids (default 0-1)")
    p.add_argument("--inits", default="0-2", help="init state ids per task (default 0-2)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--horizon", type=int, default=8, help="actions executed per policy call")
    p.add_argument(
        "--reset", choices=["soft", "hard"], default=None, help="(b)'s simulator reset (default: make_env's)"
    )
    p.add_argument("--skip-sequential", action="store_true", help="only run (b) and (c)")
    args = p.parse_args(argv)

    from lightning_vrob.sim.expert import ExpertReplayPolicy, record_expert_actions
    from lightning_vrob.sim.rollout import EpisodeSpec, RolloutStats, run_episodes

    specs = [EpisodeSpec(args.suite, t, k) for t in _ids(args.tasks) for k in _ids(args.inits)]
    print(
        f"episodes: {len(specs)} ({args.suite} tasks {args.tasks} x init states {args.inits}), "
        f"{args.image_size} px, action horizon {args.horizon}, workers {args.workers}, cpus {os.cpu_count()}"
    )
    t0 = time.perf_counter()
    actions, expert = record_expert_actions(specs)
    print(
        f"expert (no rendering, not timed below): {sum(e.success for e in expert.values())}/{len(specs)} "
        f"successes in {time.perf_counter() - t0:.1f} s"
    )
    policy = ExpertReplayPolicy(actions, chunk=args.horizon)

    # (b) first: it is the one this benchmark is about
    stats = RolloutStats()
    results = run_episodes(
        policy,
        specs,
        num_workers=args.workers,
        image_size=args.image_size,
        action_horizon=args.horizon,
        reset=args.reset,
        stats=stats,
    )
    b_wall = stats.wall_s
    b_steps = sum(r.steps for r in results)
    # one observation at reset and one after every non-final chunk: ceil(steps / horizon) observations of 2 views
    b_renders = sum(2 * max(1, math.ceil(r.steps / args.horizon)) for r in results)
    b_eps = len(results) / b_wall
    errors = [r.error for r in results if r.error]
    print(
        f"(b) runner, {args.workers} workers, batched, render per chunk: success {sum(r.success for r in results)}/"
        f"{len(results)}, wall {b_wall:.1f} s, {b_eps:.3f} episodes/s, {b_steps / b_wall:.1f} steps/s, "
        f"renders/step {b_renders / max(b_steps, 1):.2f}, "
        f"mean policy batch {stats.policy_rows / max(stats.policy_calls, 1):.2f}"
        + (f", errors {errors}" if errors else "")
    )

    steps_of = {r.key: r.steps for r in results}
    c_wall, c_steps, c_renders = pure_sim_render(
        specs, actions, steps_of, image_size=args.image_size, horizon=args.horizon, workers=args.workers
    )
    print(
        f"(c) pure sim+render of the same steps ({args.workers} processes, no policy/IPC): wall {c_wall:.1f} s, "
        f"{c_steps} steps, {c_renders} renders"
    )
    print(
        f"runner wall / pure sim+render wall: {b_wall / c_wall:.2f}x (target <= 1.15x); in-worker sim+render "
        f"{stats.sim_seconds:.1f} s summed over workers"
    )

    if not args.skip_sequential:
        a_wall, a_succ, a_steps, a_renders = sequential_batch1(
            policy, specs, image_size=args.image_size, horizon=args.horizon
        )
        a_eps = len(specs) / a_wall
        print(
            f"(a) sequential batch-1, render every step: success {sum(a_succ)}/{len(specs)}, wall {a_wall:.1f} s, "
            f"{a_eps:.3f} episodes/s, {a_steps / a_wall:.1f} steps/s, renders/step {a_renders / max(a_steps, 1):.2f}"
        )
        print(f"speed-up {b_eps / a_eps:.1f}x  (runner episodes/s over sequential batch-1, target >= 4x)")


if __name__ == "__main__":
    main()
