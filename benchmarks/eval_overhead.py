"""Closed-loop evaluation cost, side by side in one process: the runner alone vs ``ClosedLoopEvalCallback`` inside a
Trainer, on one checkpoint and the same episodes, and where the workers' time goes.

Usage::

    MUJOCO_GL=egl python benchmarks/eval_overhead.py --ckpt runs/qwen_oft_cpu_demo/checkpoints/last.ckpt \\
        [--mesh-detail 1000] [--arms runner callback callback_video] [--repeats 1] [--out results.json]

The plan is the README main command's: libero_spatial tasks 0-3, init states 30-33, clean and both black-outs
(48 episodes), 2 workers, 128 px. Arms, run in turn (the order alternates between repeats):

- ``runner``: :func:`lightning_vrob.sim.rollout.run_episodes` with the library's defaults (which set the parent's
  torch threads for the duration of the run: ``RolloutOptions.policy_threads``);
- ``runner_2threads``: the same with the parent's torch threads left at 2 (the library's behaviour before);
- ``callback``: ``ClosedLoopEvalCallback`` (no videos, no plots) in ``Trainer.validate`` of the policy;
- ``callback_video``: the same with one MP4 per condition and the plots, as the recipe's presets have it.

Printed per arm: wall seconds, episodes/min, the workers' seconds in env builds, resets, physics and rendering
(:class:`lightning_vrob.sim.rollout.RolloutStats`), the parent's seconds in policy calls, and the rest of the
workers' wall time (waiting for the policy or the scheduler, process start-up).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

PLAN = dict(suites=["libero_spatial"], task_ids=[0, 1, 2, 3], init_states=[30, 31, 32, 33])
CONDITIONS = ["clean", "blackout_third", "blackout_wrist"]


def _policy(ckpt: str):
    from lightning_vrob.module import MultiViewVLAModule

    return MultiViewVLAModule.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True).eval()


def _stats_row(stats, wall: float, n: int, workers: int) -> dict[str, float]:
    row = {
        "wall_s": wall,
        "episodes": n,
        "episodes_per_min": 60.0 * n / wall,
        "policy_s": stats.policy_seconds,
        "policy_calls": stats.policy_calls,
        "build_s": stats.build_seconds,
        "reset_s": stats.reset_seconds,
        "physics_s": stats.physics_seconds,
        "render_s": stats.render_seconds,
    }
    busy = row["build_s"] + row["reset_s"] + row["physics_s"] + row["render_s"]
    row["worker_other_s"] = workers * wall - busy  # waiting for the policy / scheduler, start-up, video encoding
    return row


def arm_runner(policy, plan, detail, workers: int, threads: int | None) -> dict[str, float]:
    from lightning_vrob.sim.rollout import RolloutStats, run_episodes

    stats = RolloutStats()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        run_episodes(
            policy, plan, num_workers=workers, image_size=128, mesh_detail=detail, stats=stats,
            results_path=Path(tmp) / "r.jsonl", policy_threads=threads,
        )  # fmt: skip
    return _stats_row(stats, time.perf_counter() - t0, len(plan), workers)


def arm_callback(policy, detail, workers: int, video: bool) -> dict[str, float]:
    import lightning as L
    import torch

    from lightning_vrob.callbacks import ClosedLoopEvalCallback
    from lightning_vrob.sim.rollout import RolloutStats, run_episodes

    stats = RolloutStats()

    def runner(pol, specs, **kw):  # the default runner, with its counters kept for the table
        return run_episodes(pol, specs, stats=stats, **kw)

    class Wrapped(L.LightningModule):  # the checkpoint's policy, with a validation step that does nothing
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def predict_action_chunk(self, views, instruction, proprio=None):
            return self.policy.predict_action_chunk(views, instruction, proprio)

        def validation_step(self, batch, batch_idx):
            return None

    with tempfile.TemporaryDirectory() as tmp:
        cb = ClosedLoopEvalCallback(
            **PLAN, conditions=CONDITIONS, runner=runner, runner_kwargs={"image_size": 128}, num_workers=workers,
            video_episodes=1 if video else 0, plots=video, progress_bar=False, dirpath=Path(tmp) / "cl",
            mesh_detail=detail,
        )  # fmt: skip
        trainer = L.Trainer(
            callbacks=[cb], logger=False, enable_progress_bar=False, enable_model_summary=False,
            default_root_dir=tmp, accelerator="cpu", devices=1,
        )  # fmt: skip
        t0 = time.perf_counter()
        trainer.validate(Wrapped(), torch.utils.data.DataLoader([0]), verbose=False)
        wall = time.perf_counter() - t0
        n = len(cb.plan)
    return _stats_row(stats, wall, n, workers)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--mesh-detail", default="full")
    p.add_argument("--arms", nargs="+", default=["runner", "runner_2threads", "callback", "callback_video"])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    from lightning_vrob.callbacks import ClosedLoopEvalCallback

    detail = int(a.mesh_detail) if a.mesh_detail.isdigit() else a.mesh_detail
    policy = _policy(a.ckpt)
    plan = ClosedLoopEvalCallback(**PLAN, conditions=CONDITIONS, runner=lambda *x, **k: []).plan
    rows: dict[str, list[dict[str, float]]] = {arm: [] for arm in a.arms}
    for r in range(a.repeats):
        for arm in a.arms if r % 2 == 0 else a.arms[::-1]:
            if arm == "runner":
                row = arm_runner(policy, plan, detail, a.workers, None)
            elif arm == "runner_2threads":
                row = arm_runner(policy, plan, detail, a.workers, 2)
            elif arm in ("callback", "callback_video"):
                row = arm_callback(policy, detail, a.workers, arm == "callback_video")
            else:
                raise SystemExit(f"--arms: unknown arm {arm!r}")
            rows[arm].append(row)
            print(f"[{arm} #{r}] " + "  ".join(f"{k} {v:.1f}" for k, v in row.items()), flush=True)
    med = {arm: {k: statistics.median(x[k] for x in rs) for k in rs[0]} for arm, rs in rows.items()}
    base = med.get("runner")
    print(
        f"\nmedians over {a.repeats} round(s), mesh detail {a.mesh_detail}, {len(plan)} episodes, {a.workers} workers"
    )
    for arm, m in med.items():
        ratio = f" ({m['wall_s'] / base['wall_s']:.2f}x the runner)" if base else ""
        print(
            f"  {arm:>16}: {m['wall_s']:6.1f} s{ratio}, {m['episodes_per_min']:5.1f} ep/min | workers: build "
            f"{m['build_s']:.1f} s, reset {m['reset_s']:.1f} s, physics {m['physics_s']:.1f} s, render "
            f"{m['render_s']:.1f} s, other {m['worker_other_s']:.1f} s | policy {m['policy_s']:.1f} s"
        )
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"mesh_detail": a.mesh_detail, "rounds": rows, "medians": med}, indent=2))
        os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
