"""Success parity between render details: one checkpoint on the same held-out episodes at full and reduced mesh
detail, paired (exact McNemar).

Usage::

    MUJOCO_GL=egl python benchmarks/detail_parity.py --ckpt path/to/checkpoint.ckpt --budget 1000 \\
        --out benchmarks/results/detail_parity/<name> [--conditions clean] [--init-states 30-39]

The episodes are the study's: libero_spatial tasks 0-3, init states 30-39 (never a testbed demo's start), episode
seeds from :func:`lightning_vrob.callbacks.closed_loop_eval.build_episode_plan` with seed 0, 2 workers, 128 px.
Each detail's episodes are appended to ``<out>/<detail>.jsonl`` as they finish (a rerun resumes), and
``<out>/summary.json`` gets k/n, 95 % Wilson intervals and the exact McNemar p per condition.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--budget", type=int, default=1000)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--conditions", nargs="+", default=["clean"])
    p.add_argument("--init-states", default="30-39")
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)

    from lightning_vrob.callbacks.closed_loop_eval import build_episode_plan
    from lightning_vrob.data.generate import parse_tasks
    from lightning_vrob.metrics import mcnemar_exact, wilson_interval
    from lightning_vrob.module import MultiViewVLAModule
    from lightning_vrob.sim.rollout import RolloutStats, run_episodes

    inits = parse_tasks(a.init_states, "--init-states")
    plan = build_episode_plan(["libero_spatial"], [0, 1, 2, 3], inits, a.conditions, seed=0)
    policy = MultiViewVLAModule.load_from_checkpoint(a.ckpt, map_location="cpu", weights_only=True).eval()
    a.out.mkdir(parents=True, exist_ok=True)
    results, timing = {}, {}
    for detail in ("full", a.budget):
        stats = RolloutStats()
        tag = "full" if detail == "full" else f"faces{detail}"
        results[tag] = run_episodes(
            policy, plan, num_workers=a.workers, image_size=128, mesh_detail=detail, stats=stats,
            results_path=a.out / f"{tag}.jsonl",
        )  # fmt: skip
        timing[tag] = {"wall_s": stats.wall_s, "episodes_run": stats.episodes}
    summary: dict = {"ckpt": a.ckpt, "budget": a.budget, "episodes": len(plan), "timing": timing, "conditions": {}}
    full_tag, red_tag = "full", f"faces{a.budget}"
    for cond in a.conditions:
        rows = {}
        for tag in (full_tag, red_tag):
            ok = [bool(r.success) for r in results[tag] if r.condition == cond and not r.error]
            lo, hi = wilson_interval(sum(ok), len(ok))
            rows[tag] = {"k": sum(ok), "n": len(ok), "lo": lo, "hi": hi, "successes": ok}
        paired = [
            (bool(x.success), bool(y.success))
            for x, y in zip(results[full_tag], results[red_tag], strict=True)
            if x.condition == cond and not x.error and not y.error
        ]
        test = mcnemar_exact([x for x, _ in paired], [y for _, y in paired])
        summary["conditions"][cond] = {**{t: {k: v for k, v in r.items() if k != "successes"} for t, r in rows.items()},
                                       "mcnemar": test}  # fmt: skip
        f, r = rows[full_tag], rows[red_tag]
        print(
            f"{cond}: full {f['k']}/{f['n']} [{f['lo']:.2f}, {f['hi']:.2f}]  faces<={a.budget} {r['k']}/{r['n']} "
            f"[{r['lo']:.2f}, {r['hi']:.2f}]  McNemar b01 {test['b01']:.0f} b10 {test['b10']:.0f} p {test['p_value']:.3f}"
        )
    tmp = a.out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=float))
    os.replace(tmp, a.out / "summary.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
