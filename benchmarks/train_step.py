"""Clean training-step time of MultiViewVLAModule (median of N), side by side in one process.

    python benchmarks/train_step.py --batch 8 --size 224 --repeats 10
    python benchmarks/train_step.py --preset --variants cnn,mobilenet --image-sizes 64 96 128 --threads 1 \
        --out benchmarks/results/train_step_encoders.json   # the v3 study's resolution choice (issue 27)

A step is forward + backward + AdamW update on a fixed batch of two ``size`` x ``size`` views. Variants:
the tiny offline Qwen3.5 (LoRA, as the recipes), the small two-CNN backbone, the ImageNet MobileNetV2 (its weights
from the local cache: ``vrob-weights --fetch-weights``). ``--preset``: the CPU testbed's model settings
(``recipes/configs/cpu_policy.yaml``: head sizes, proprio; batch 32 unless ``--batch`` is given). With several
``--image-sizes`` the variants x sizes are timed in rounds (one median per round, interleaved), so a load that
changes during the run moves every cell alike; the record holds each cell's median over rounds and its ratio to the
first variant at the first size.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _common import median_time, random_batch  # noqa: E402

from lightning_vrob.module import MultiViewVLAModule  # noqa: E402


def step_fn(module: MultiViewVLAModule, batch: dict):
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        module.action_loss(batch).backward()
        opt.step()

    return step


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=None, help="default 8 (--preset: the preset's 32)")
    ap.add_argument("--size", type=int, default=None, help="raw view size (default 224; --preset: the preset's 128)")
    ap.add_argument("--image-size", type=int, default=224, help="backbone input size (paper: 256)")
    ap.add_argument("--image-sizes", type=int, nargs="+", default=None, help="several backbone input sizes, in rounds")
    ap.add_argument("--rounds", type=int, default=3, help="rounds over variants x --image-sizes")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="tiny-qwen3.5,cnn")
    ap.add_argument("--preset", action="store_true", help="the CPU testbed's model settings")
    ap.add_argument("--out", type=Path, default=None, help="write the record here (JSON)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.image_sizes:
        return sweep(args)
    if args.out is not None:  # the single-size path prints; only the sweep writes a record
        ap.error("--out: needs --image-sizes (the record is the sweep's)")
    kw, b, size = shape(args)
    batch = random_batch(b, size, proprio=kw.get("proprio_dim", 8))
    print(f"batch {b}, two {size}px views -> {args.image_size}px, {args.threads} threads, median of {args.repeats}")
    for name in args.variants.split(","):
        m = MultiViewVLAModule(backbone=name, image_size=args.image_size, **kw).train()
        med, times = median_time(step_fn(m, batch), args.repeats)
        print(
            f"{name:14s} clean step {med * 1e3:8.1f} ms  (min {min(times) * 1e3:.1f}, max {max(times) * 1e3:.1f}; "
            f"{m.num_trainable_parameters():,} trainable)"
        )


def preset_model() -> dict:
    """The CPU testbed preset's model settings that shape a step (not its backbone or image size)."""
    import yaml

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "recipes" / "configs" / "cpu_policy.yaml").read_text())
    keep = ("hidden_size", "head_mlp_dim", "proprio_dim")
    return {k: v for k, v in cfg["model"].items() if k in keep}


def shape(args: argparse.Namespace) -> tuple[dict, int, int]:
    """The model settings, batch and raw view size a step is timed at (``--preset`` or the plain defaults)."""
    kw = preset_model() if args.preset else {}
    return kw, args.batch or (32 if args.preset else 8), args.size or (128 if args.preset else 224)


def sweep(args: argparse.Namespace) -> dict:
    """Every variant at every ``--image-sizes``, in ``--rounds`` interleaved rounds; the record (and ``--out``)."""
    import json
    import platform
    import statistics

    kw, b, size = shape(args)
    batch = random_batch(b, size, proprio=kw.get("proprio_dim", 8))
    variants = args.variants.split(",")
    cells = [(v, s) for v in variants for s in args.image_sizes]
    steps = {}
    for v, s in cells:
        m = MultiViewVLAModule(backbone=v, image_size=s, **kw).train()
        steps[(v, s)] = (step_fn(m, batch), m.num_trainable_parameters())
    per_round: dict[tuple[str, int], list[float]] = {c: [] for c in cells}
    print(f"batch {b}, two {size}px views, {args.threads} threads, {args.rounds} rounds x median of {args.repeats}")
    for r in range(args.rounds):
        for c in cells:
            med, _ = median_time(steps[c][0], args.repeats)
            per_round[c].append(med)
        print(f"round {r + 1}: " + ", ".join(f"{v}@{s} {per_round[(v, s)][-1] * 1e3:.0f} ms" for v, s in cells))
    base = statistics.median(per_round[cells[0]])
    record = {
        "command": "python benchmarks/train_step.py " + " ".join(sys.argv[1:]),
        "machine": {"cpus": os.cpu_count(), "torch": torch.__version__, "python": platform.python_version()},
        "batch": b, "raw_size": size, "threads": args.threads, "rounds": args.rounds, "repeats": args.repeats,
        "model": kw,
        "cells": [
            {"variant": v, "image_size": s, "step_ms": round(statistics.median(per_round[(v, s)]) * 1e3, 1),
             "rounds_ms": [round(x * 1e3, 1) for x in per_round[(v, s)]], "trainable": steps[(v, s)][1],
             "vs_first": round(statistics.median(per_round[(v, s)]) / base, 2)}
            for v, s in cells
        ],
    }  # fmt: skip
    for c in record["cells"]:
        print(f"{c['variant']:12s} @{c['image_size']:4d}px  {c['step_ms']:8.1f} ms  x{c['vs_first']:.2f}  "
              f"({c['trainable']:,} trainable)")  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()
