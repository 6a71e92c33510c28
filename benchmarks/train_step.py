"""Clean training-step time of MultiViewVLAModule (median of N), side by side in one process.

    python benchmarks/train_step.py --batch 8 --size 224 --repeats 10

A step is forward + backward + AdamW update on a fixed batch of two ``size`` x ``size`` views. Variants:
the tiny offline Qwen3.5 (LoRA, as the recipes) and the small two-CNN backbone.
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
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", type=int, default=224, help="raw view size (the module resizes to --image-size)")
    ap.add_argument("--image-size", type=int, default=224, help="backbone input size (paper: 256)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="tiny-qwen3.5,cnn")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    batch = random_batch(args.batch, args.size)
    print(
        f"batch {args.batch}, two {args.size}px views -> {args.image_size}px, {args.threads} threads, "
        f"median of {args.repeats}"
    )
    for name in args.variants.split(","):
        m = MultiViewVLAModule(backbone=name, image_size=args.image_size).train()
        med, times = median_time(step_fn(m, batch), args.repeats)
        print(
            f"{name:14s} clean step {med * 1e3:8.1f} ms  (min {min(times) * 1e3:.1f}, max {max(times) * 1e3:.1f}; "
            f"{m.num_trainable_parameters():,} trainable)"
        )


if __name__ == "__main__":
    main()
