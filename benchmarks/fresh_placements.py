"""How far "held-out" generalises: one checkpoint on fixed held-out init states vs freshly sampled placements.

    python benchmarks/fresh_placements.py --ckpt <checkpoint> [--suite libero_spatial] [--tasks 0-3] \\
        [--fixed 30-39] [--fresh 0-9] [--json benchmarks/results/fresh_placements.json]

LIBERO's fixed init states are 50 per task; a held-out split of them is small. ``EpisodeSpec(start="fresh")`` places
the objects with LIBERO's own placement initializer seeded by ``init_state`` (a start no fixed init state has). This
runs the clean condition on both sources for the same tasks and prints k/n with 95 % Wilson intervals per task and
pooled, and an exact two-sided Fisher test of the pooled rates (the two sources share no episode: not paired).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from lightning_vrob.metrics import wilson_interval  # noqa: E402
from lightning_vrob.sim.liberoplus_eval import parse_task_ids  # noqa: E402


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided exact Fisher p of successes k1/n1 against k2/n2 (SciPy's)."""
    from scipy.stats import fisher_exact as fisher

    return float(fisher([[k1, n1 - k1], [k2, n2 - k2]], alternative="two-sided").pvalue)


def main() -> None:
    from lightning_vrob.module import MultiViewVLAModule
    from lightning_vrob.sim.rollout import EpisodeSpec, run_episodes

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default="0-3")
    p.add_argument("--fixed", default="30-39", help="fixed init-state indices (held out from the demos)")
    p.add_argument("--fresh", default="0-9", help="placement seeds")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--mesh-detail", default="full")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    tasks = parse_task_ids(args.tasks) or []
    specs = [EpisodeSpec(args.suite, t, i) for t in tasks for i in parse_task_ids(args.fixed) or []]
    specs += [EpisodeSpec(args.suite, t, s, start="fresh") for t in tasks for s in parse_task_ids(args.fresh) or []]
    policy = MultiViewVLAModule.load_from_checkpoint(args.ckpt, map_location="cpu").eval()
    t0 = time.perf_counter()
    detail = None if args.mesh_detail == "full" else int(args.mesh_detail)
    results = run_episodes(policy, specs, num_workers=args.workers, mesh_detail=detail, show_progress=True)
    out: dict = {"ckpt": args.ckpt, "suite": args.suite, "seconds": round(time.perf_counter() - t0, 1), "rows": {}}
    for source in ("fixed", "fresh"):
        rs = [r for r in results if r.start == source and not r.error]
        row = {"k": sum(r.success for r in rs), "n": len(rs)}
        row["per_task"] = {t: f"{sum(r.success for r in rs if r.task_id == t)}/{sum(r.task_id == t for r in rs)}"
                           for t in tasks}  # fmt: skip
        row["interval"] = wilson_interval(row["k"], row["n"]) if row["n"] else None
        out["rows"][source] = row
        print(f"{source}: {row['k']}/{row['n']} {row['interval']} per task {row['per_task']}")
    a, b = out["rows"]["fixed"], out["rows"]["fresh"]
    out["fisher_p"] = fisher_exact(a["k"], a["n"], b["k"], b["n"]) if a["n"] and b["n"] else None
    print(f"Fisher exact p = {out['fisher_p']}; {out['seconds']} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
