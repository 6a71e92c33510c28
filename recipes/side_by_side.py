#!/usr/bin/env python
"""Train several arms of one preset side by side (one process each, sharing the cores), then one report.

The README's main command: the CPU testbed's SFT and Direct AT, trained at the same time on the same demos and
evaluated at every checkpoint on the same held-out episodes, one curves picture for both::

    python recipes/side_by_side.py --config recipes/configs/cpu_demo_side_by_side.yaml

A side-by-side file names the base preset and the arms, each a mapping of the recipe's option groups that it
changes (``arms: {sft: null, direct_at: {at: {enabled: true, eps: 0.00784}}}``). Arm ``a`` trains in
``<out>/a`` exactly as ``python recipes/qwen_oft.py --config <preset> --config <out>/a/arm.yaml`` would, its
console in ``<out>/a/console.log``; the report (tables, ``curves.png``, reliance maps; the first arm is the
baseline of the paired tests) goes to ``<out>/report``. Running the same command again resumes every arm from its
``last.ckpt`` and skips arms that finished. More recipe options for every arm go after ``--extra``, e.g.
``--extra '[--train.max_steps, 300]'``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))  # run from a checkout without install

from jsonargparse import CLI  # noqa: E402

from lightning_vrob.recipe import RecipeConfigError  # noqa: E402
from lightning_vrob.recipe.side_by_side import run_side_by_side  # noqa: E402


def main(
    preset: str,
    arms: dict[str, Any],
    out: str | None = None,
    recipe: str = str(Path(__file__).resolve().parent / "qwen_oft.py"),
    parallel: int | None = None,
    overwrite: bool = False,
    extra: list[str] | None = None,
) -> int:
    """Train the arms of ``preset`` side by side, then write the report over them.

    Args:
        preset: the base preset (YAML) of every arm, e.g. ``recipes/configs/cpu_demo.yaml``.
        arms: ``{name: overrides}``, in order (the first is the report's baseline); ``overrides`` changes the
            recipe's option groups (``{at: {enabled: true}}``), null keeps the preset.
        out: the comparison's folder (default ``runs/<preset name>``); arm ``a`` trains in ``<out>/a``.
        recipe: the recipe script each arm runs.
        parallel: arms trained at the same time (default: the number of arms, at most the cores); each gets
            ``cores // parallel`` torch threads and rollout workers.
        overwrite: delete the arms' folders first and train every arm afresh.
        extra: more recipe options given to every arm (``[--train.max_steps, 300]``).
    """
    try:
        record = run_side_by_side(
            preset, arms, recipe=recipe, out=out, parallel=parallel, overwrite=overwrite, extra=extra or ()
        )
    except RecipeConfigError as err:
        sys.exit(f"error: {err}")
    failed = [name for name, a in record["arms"].items() if a.get("returncode") != 0]
    print(json.dumps({"success": record.get("report", {}).get("success", {})}, indent=1))
    for name, a in record["arms"].items():
        print(f"{name}: {a['state']}, {a.get('wall_s', 0):.0f} s, exit code {a.get('returncode')}")
    files = record.get("report", {}).get("files", {})
    if "curves.png" in files:
        print(f"curves: {files['curves.png']}")
    print(f"report: {Path(record['out']) / 'report'}; wall time {record['wall_s']:.0f} s "
          f"(demonstrations {record['prepare_s']:.0f} s)")  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(CLI(main, as_positional=False))
