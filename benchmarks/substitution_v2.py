"""The substitution intervention on the v2 study's checkpoints: is a removed view's loss a reaction to the black frame?

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/substitution_v2.py --ckpt-dir <dir with <run>.pt>

For each checkpoint (``<run>.pt`` in ``--ckpt-dir``: the v2 study's last checkpoints, step 5,000 (8,000 for the long
Swap arm), recovered from git history as docs/results.md section 4 says) it runs the study's 40 held-out episodes
(libero_spatial tasks 0-3, init states 30-39, the study's seeds, 128 px, full mesh detail as v2) under
``swap_third`` and ``swap_wrist``: the view replaced at every policy call by the same camera's frame of another
task's demo at the matching step (:class:`lightning_vrob.sim.rollout.SubstitutionBank`). The bank: two expert demos
per task (init states 0 and 1, generated here at v2's detail with the study's generator settings, i.e. two of the
demos v2 trained on), seed 0.

Each episode's record is appended to ``benchmarks/results/collapse_study/<run>/eval/step=<S>/substitution.jsonl``
(resumable), beside v2's own records of the same checkpoint (clean, black-out and mean-gray of each view), so the
study's report has the condition too; ``<out>/summary.json`` and ``<out>/table.md`` (default ``<out>``:
``benchmarks/results/substitution_v2``) put them side by side: k/n with Wilson intervals, the regime under each
removal kind, and exact McNemar p-values of substitution against black-out and gray, paired by episode.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "benchmarks" / "results" / "collapse_study"
RUNS = ("sft_s0", "direct_at_s2", "sft_swap_s0")
TASKS, INITS, SUITE = (0, 1, 2, 3), tuple(range(30, 40)), "libero_spatial"
REMOVALS = ("blackout", "gray", "swap")


def bank_demos(out: Path, workers: int) -> Path:
    """Two demos per task at full detail from init states 0 and 1 (resumable; the generator's own resume)."""
    from lightning_vrob.data.generate import generate_demos

    d = out / "bank_demos"
    generate_demos(SUITE, list(TASKS), 2, d, image_size=128, workers=workers, init_states=[0, 1, 2, 3, 4, 5])
    return d


def last_step(run: str) -> int:
    """The run's last evaluated checkpoint in the study (5,000; 8,000 for a continuation twice as long)."""
    steps = [int(d.name[5:]) for d in (STUDY / run / "eval").glob("step=*") if (d / "views.jsonl").is_file()]
    if not steps:  # its last checkpoint is not known before the study has evaluated it
        raise SystemExit(f"--runs: {run!r} has no evaluated checkpoint in {STUDY} yet; run the study first")
    return max(steps)


def last_folder(run: str) -> Path:
    """The study's records of the run's last evaluated checkpoint."""
    return STUDY / run / "eval" / f"step={last_step(run)}"


def records_file(run: str) -> Path:
    """Where a run's substitution episodes go: beside the study's own records of the same checkpoint, so the study's
    report (``collapse_study.py --report``) reads them with the rest (Table 3's swap columns, the regime under
    substitution)."""
    return last_folder(run) / "substitution.jsonl"


def v2_records(run: str) -> list[dict[str, Any]]:
    from lightning_vrob._jsonio import read_jsonl

    folder = last_folder(run)
    return [r for f in ("views.jsonl", "final.jsonl") if (folder / f).is_file() for r in read_jsonl(folder / f).rows]


def last_probe(run: str) -> dict[str, float]:
    """The offline probe's shares at the run's last validation (its ``metrics.csv``), to set beside the closed loop."""
    import csv

    path = STUDY / run / "csv" / "metrics.csv"
    rows = [r for r in csv.DictReader(path.open())] if path.is_file() else []
    rows = [r for r in rows if r.get("val/probe/blackout_share_third")]
    keys = ("val/probe/blackout_share_third", "val/probe/grad_share_third")
    return {k.rsplit("/", 1)[1]: float(rows[-1][k]) for k in keys if rows and rows[-1].get(k)}


def table(runs: list[str], out: Path) -> dict[str, Any]:
    """The table and summary of every run with substitution records in ``out``: those already there first (in their
    order), then ``runs``."""
    from lightning_vrob._jsonio import read_jsonl
    from lightning_vrob.metrics import mcnemar_exact, regime, wilson_interval

    before = list(json.loads((out / "summary.json").read_text())) if (out / "summary.json").is_file() else []
    runs = [r for r in dict.fromkeys([*before, *runs]) if records_file(r).is_file()]
    summary: dict[str, Any] = {}
    lines = [
        "| run | clean | blackout third / wrist | gray third / wrist | swap third / wrist | regime: black / gray / swap |",
        "|---|---|---|---|---|---|",
    ]
    for run in runs:
        recs = v2_records(run) + read_jsonl(records_file(run)).rows
        by: dict[str, dict[tuple[int, int], bool]] = {}
        for r in recs:
            if r.get("error") or r["init_state"] not in INITS:
                continue
            by.setdefault(r["condition"], {})[(r["task_id"], r["init_state"])] = bool(r["success"])
        cells: dict[str, Any] = {}
        for cond in ["clean", *(f"{k}_{v}" for k in REMOVALS for v in ("third", "wrist"))]:
            got = by.get(cond, {})
            k, n = sum(got.values()), len(got)
            lo, hi = wilson_interval(k, n) if n else (float("nan"), float("nan"))
            cells[cond] = {"k": k, "n": n, "lo": lo, "hi": hi}
        regimes = {}
        for kind in REMOVALS:
            c, t, w = (cells[x] for x in ("clean", f"{kind}_third", f"{kind}_wrist"))
            if c["n"] and t["n"] and w["n"]:
                regimes[kind] = regime(c["k"] / c["n"], t["k"] / t["n"], w["k"] / w["n"])
        tests = {}
        for view in ("third", "wrist"):
            for other in ("blackout", "gray"):
                a, b = by.get(f"swap_{view}", {}), by.get(f"{other}_{view}", {})
                keys = sorted(set(a) & set(b))
                if keys:  # b10: episodes solved under substitution and lost under the other removal
                    tests[f"swap_{view} vs {other}_{view}"] = mcnemar_exact([a[x] for x in keys], [b[x] for x in keys])
        summary[run] = {"step": last_step(run), "cells": cells, "regimes": regimes, "mcnemar": tests,
                        "probe": last_probe(run)}  # fmt: skip

        def f(c: str, cells: dict[str, Any] = cells) -> str:
            x = cells[c]
            return f"{x['k']}/{x['n']}" if x["n"] else "-"

        lines.append(
            f"| {run} | {f('clean')} | {f('blackout_third')} / {f('blackout_wrist')} | {f('gray_third')} / "
            f"{f('gray_wrist')} | **{f('swap_third')} / {f('swap_wrist')}** | "
            f"{' / '.join(regimes.get(k, '-') for k in REMOVALS)} |"
        )
    text = "\n".join(lines) + "\n"
    (out / "table.md").write_text(text, encoding="utf-8")
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1))
    os.replace(tmp, out / "summary.json")
    print(text)
    return summary


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt-dir", type=Path, required=True, help="folder with <run>.pt for each run")
    ap.add_argument("--runs", nargs="+", default=list(RUNS))
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "substitution_v2")
    ap.add_argument("--demos", type=Path, default=None, help="the bank's demos (default: generate two per task)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--table-only", action="store_true", help="only rebuild the table from the records")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.table_only:
        return table(a.runs, a.out)

    from lightning_vrob.callbacks._episode_plan import build_episode_plan
    from lightning_vrob.data import MultiViewChunkDataset
    from lightning_vrob.module import MultiViewVLAModule
    from lightning_vrob.sim.rollout import SubstitutionBank, run_episodes

    demos = a.demos if a.demos is not None else bank_demos(a.out, a.workers)
    bank = SubstitutionBank.from_dataset(MultiViewChunkDataset(demos), per_task=2, seed=0)
    (a.out / "bank.json").write_text(json.dumps(bank.describe(), indent=1))
    print(bank, flush=True)
    specs = build_episode_plan([SUITE], list(TASKS), list(INITS), ["swap_third", "swap_wrist"], seed=0)
    for run in a.runs:
        policy = MultiViewVLAModule.load_from_checkpoint(str(a.ckpt_dir / f"{run}.pt"), map_location="cpu").eval()
        run_episodes(policy, specs, num_workers=a.workers, results_path=records_file(run),
                     image_size=128, retry_errors=True, substitution_bank=bank, show_progress=True)  # fmt: skip
    return table(a.runs, a.out)


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
