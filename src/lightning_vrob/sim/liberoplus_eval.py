"""Evaluate a checkpoint on LIBERO-Plus's official variants: ``python -m lightning_vrob.sim.liberoplus_eval``.

    python -m lightning_vrob.sim.liberoplus_eval --ckpt runs/qwen_oft_cpu/last.ckpt --suite libero_spatial \\
        --tasks 0-3 --out runs/liberoplus_spatial [--per-axis 20] [--train-data <the training demos>]

It lists the official variants of the given tasks (:func:`~lightning_vrob.sim.liberoplus_env.plan_liberoplus_variants`;
light and background are counted as skipped unless the benchmark's assets are built, layout variants whose objects
LIBERO's env code lacks too), writes ``plan.json`` (variants per axis, skipped ones by reason), runs one episode per
variant (the benchmark's protocol: its first init state; resumable from ``episodes.jsonl``), and prints the
paper-style table on the official variants (``table.md``). ``--train-data`` checks the evaluation against the
training demos: start states (a variant starts from its base task's init state 0, often a training start) and
instructions (the LIBERO convention the data follows; :mod:`lightning_vrob.sim.instructions`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from lightning_vrob._jsonio import write_text_atomic
from lightning_vrob.conditions import SHIFT_AXES

__all__ = ["main", "parse_task_ids"]


def parse_task_ids(text: str | None) -> list[int] | None:
    """``"0-3,7"`` -> ``[0, 1, 2, 3, 7]``; None or ``"all"`` -> None.

    Raises:
        ValueError: a part that is not an int or a range ``a-b`` with a <= b.
    """
    if text is None or text == "all":
        return None
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        if not lo.isdigit() or (hi and (not hi.isdigit() or int(hi) < int(lo))):
            raise ValueError(f"--tasks: expected ids and ranges such as '0-3,7', got {text!r}")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m lightning_vrob.sim.liberoplus_eval", description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", required=True, help="a MultiViewVLAModule checkpoint (lean or full)")
    p.add_argument("--suite", required=True, help="libero_spatial, libero_object, libero_goal or libero_10")
    p.add_argument("--tasks", default=None, help="task ids of the suite whose variants run, e.g. 0-3 (default all)")
    p.add_argument("--axes", default=",".join(SHIFT_AXES), help="comma-separated axes (default all seven)")
    p.add_argument("--per-axis", type=int, default=None, help="a seeded subsample of at most N variants per axis")
    p.add_argument("--seed", type=int, default=0, help="subsample and episode seed")
    p.add_argument("--out", required=True, help="output folder (episodes.jsonl, plan.json, table.md)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--image-size", type=int, default=128, help="rendered frame size (the policy resizes)")
    p.add_argument("--mesh-detail", default="full", help="'full' (the benchmark's meshes) or a face budget")
    p.add_argument("--instruction-source", default="auto", choices=("auto", "bddl", "task_language"))
    p.add_argument("--train-data", default=None, help="the training dataset, to check start states and instructions")
    p.add_argument("--train-overlap", default="warn", choices=("raise", "warn"), help="a variant at a training start")
    p.add_argument("--root", default=None, help="the LIBERO-Plus root (default: LIBERO_PLUS_ROOT, the installed files)")
    return p.parse_args(argv)


def _train_checks(path: str | None) -> dict[str, Any]:
    if path is None:
        return {}
    from lightning_vrob.data import MultiViewDataModule

    dm = MultiViewDataModule(path, batch_size=1, val_fraction=0.0)
    dm.setup("fit")
    return {"train_init_states": dm.train_init_states, "train_instructions": dm.train_instructions}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the evaluation (see the module docstring); returns the plan's counts and the table's rows."""
    from lightning_vrob.module import MultiViewVLAModule
    from lightning_vrob.report import load_run
    from lightning_vrob.report.markdown import to_markdown
    from lightning_vrob.report.tables import success_table
    from lightning_vrob.sim.liberoplus_env import plan_liberoplus_variants
    from lightning_vrob.sim.rollout import run_episodes

    args = _args(argv)
    axes = [a.strip() for a in args.axes.split(",") if a.strip()]
    bad = [a for a in axes if a not in SHIFT_AXES]
    if bad:
        raise SystemExit(f"--axes: expected axes from {list(SHIFT_AXES)}, got {bad}")
    plan = plan_liberoplus_variants(
        args.suite, parse_task_ids(args.tasks), axes, per_axis=args.per_axis, seed=args.seed, root=args.root
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"suite": args.suite, "tasks": args.tasks, "per_axis": args.per_axis, "seed": args.seed,
               **plan.summary()}  # fmt: skip
    write_text_atomic(out / "plan.json", json.dumps(summary, indent=1))
    print(f"{len(plan.tasks)} official variants: {summary['variants']}; skipped: {summary['skipped']}")
    if not plan.tasks:
        return summary
    policy = MultiViewVLAModule.load_from_checkpoint(args.ckpt, map_location="cpu")
    policy.eval()
    run_episodes(
        policy, plan.specs(args.seed), num_workers=args.workers, results_path=out / "episodes.jsonl",
        image_size=args.image_size, mesh_detail=None if args.mesh_detail == "full" else int(args.mesh_detail),
        instruction_source=args.instruction_source, on_train_overlap=args.train_overlap, show_progress=True,
        **_train_checks(args.train_data),
    )  # fmt: skip
    table = success_table([load_run(out, name=Path(args.ckpt).stem)], official=True)
    text = "## Success rates (%) on LIBERO-Plus's official variants\n\n" + to_markdown(table) + "\n"
    (out / "table.md").write_text(text, encoding="utf-8")
    print(text)
    summary["table"] = {c: (None if table[c].isna().all() else float(table[c].iloc[0])) for c in table.columns}
    return summary


if __name__ == "__main__":
    main()
