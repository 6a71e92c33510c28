"""Step time of clean training vs FastATCallback vs ViewSwapCallback, side by side in one run.

For each model the variants alternate step by step inside one ``Trainer.fit`` (clean, FastAT, ViewSwap, then
the next cycle in rotated order), so the background load of a shared machine hits all of them alike; the
reported number is the median over each variant's steps of the interval from ``on_train_batch_start`` (before
the attack) to ``on_train_batch_end`` (after the optimiser step). The first cycles are discarded as warm-up.
FastAT and ViewSwap run on every one of their steps (``prob=1``, the worst case); the paper's AT+Swap recipe (AT
on 75% of the steps, Swap on 25%) is reported as the amortised ``0.75 * FastAT + 0.25 * ViewSwap``.

Targets: FastAT <= 2.05x clean (one extra forward plus an input-only backward is the floor), ViewSwap <= 1.02x.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/callbacks.py --backbone tiny-qwen3.5 --backbone cnn --backbone toy

``tiny-qwen3.5`` and ``cnn`` are built through ``lightning_vrob.module.MultiViewVLAModule`` (``.tiny(...)`` when
the class provides it); ``toy`` is the two-CNN policy of ``tests/_toy.py`` and needs nothing else.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from torch.utils.data import DataLoader, Dataset

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from lightning_vrob.callbacks.fast_at import FastATCallback  # noqa: E402
from lightning_vrob.callbacks.view_swap import ViewSwapCallback  # noqa: E402

VARIANTS = ("clean", "FastAT", "ViewSwap")


class Alternate(Callback):
    """Runs the callbacks of one variant per training step, cycling through the variants, and times each step.

    Cycle ``c`` visits the variants in an order rotated by ``c``; the first ``warmup`` cycles are not recorded.
    The timed interval is this callback's ``on_train_batch_start`` to its ``on_train_batch_end``: the variant's
    own hooks run inside it, then the training step, backward and optimiser step.
    """

    def __init__(self, variants: dict[str, list[Callback]], warmup: int) -> None:
        self.variants = variants
        self.names = list(variants)
        self.warmup = warmup
        self.times: dict[str, list[float]] = {n: [] for n in self.names}
        self._k = 0
        self._t0 = 0.0
        self._current = self.names[0]

    def _name(self) -> str:
        n = len(self.names)
        cycle, pos = divmod(self._k, n)
        return self.names[(pos + cycle) % n]

    def setup(self, trainer, pl_module, stage):  # type: ignore[override]
        for cbs in self.variants.values():
            for cb in cbs:
                cb.setup(trainer, pl_module, stage)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):  # type: ignore[override]
        self._current = self._name()
        self._t0 = time.perf_counter()
        for cb in self.variants[self._current]:
            cb.on_train_batch_start(trainer, pl_module, batch, batch_idx)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):  # type: ignore[override]
        dt = time.perf_counter() - self._t0
        for cb in self.variants[self._current]:
            cb.on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        if self._k >= self.warmup * len(self.names):
            self.times[self._current].append(dt)
        self._k += 1


class FixedBatches(Dataset):
    """``n`` copies of one pre-built sample (no data-loading cost in the timed interval)."""

    def __init__(self, sample: dict[str, Any], n: int) -> None:
        self.sample, self.n = sample, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.sample


def make_sample(image_size: int, chunk_len: int, action_dim: int, proprio_dim: int) -> dict[str, Any]:
    g = torch.Generator().manual_seed(0)
    sample: dict[str, Any] = {
        "views": {v: torch.rand(3, image_size, image_size, generator=g) for v in ("third", "wrist")},
        "instruction": "put the black bowl on the plate",
        "actions": torch.randn(chunk_len, action_dim, generator=g),
    }
    if proprio_dim:
        sample["proprio"] = torch.randn(proprio_dim, generator=g)
    return sample


def build_model(name: str, image_size: int) -> tuple[L.LightningModule, dict[str, Any]]:
    """The module and the sample layout it expects."""
    if name == "toy":
        from _toy import ToyPolicy

        model = ToyPolicy(image_size=image_size, width=32, chunk_len=8, action_dim=7)
        return model, {"chunk_len": 8, "action_dim": 7, "proprio_dim": 8}
    from lightning_vrob.module import MultiViewVLAModule

    kw: dict[str, Any] = {"image_size": image_size}
    if hasattr(MultiViewVLAModule, "tiny"):
        model = MultiViewVLAModule.tiny(backbone=name, **kw)
    else:
        model = MultiViewVLAModule(backbone=name, **kw)
    hp = model.hparams
    return model, {"chunk_len": hp.chunk_len, "action_dim": hp.action_dim, "proprio_dim": hp.proprio_dim}


def callbacks_for(variant: str) -> list[Callback]:
    if variant == "clean":
        return []
    if variant == "FastAT":
        return [FastATCallback(eps=1 / 255, ramp_steps=0)]
    if variant == "ViewSwap":
        return [ViewSwapCallback(prob=1.0)]
    raise ValueError(f"variant: unknown {variant!r}")


def run_backbone(name: str, args: argparse.Namespace) -> dict[str, Any]:
    t0 = time.perf_counter()
    model, layout = build_model(name, args.image_size)
    build_s = time.perf_counter() - t0
    sample = make_sample(args.image_size, **layout)
    n_batches = (args.steps + args.warmup) * len(VARIANTS)
    loader = DataLoader(FixedBatches(sample, args.batch_size * n_batches), batch_size=args.batch_size)
    alt = Alternate({v: callbacks_for(v) for v in VARIANTS}, args.warmup)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=(args.steps + args.warmup) * len(VARIANTS),
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=[alt],
    )
    trainer.fit(model, loader)
    times = alt.times
    med = {v: statistics.median(t) for v, t in times.items()}
    n_params = sum(p.numel() for p in model.parameters())
    n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    print(
        f"\n== {name}: image {args.image_size}px, batch {args.batch_size}, {len(times['clean'])} timed steps per "
        f"variant, {n_params / 1e6:.1f}M params ({n_train / 1e6:.2f}M trainable), built in {build_s:.1f}s"
    )
    out: dict[str, Any] = {"backbone": name, "image_size": args.image_size, "batch_size": args.batch_size}
    for v in VARIANTS:
        q = statistics.quantiles(times[v], n=4) if len(times[v]) >= 4 else [med[v]] * 3
        ratio = med[v] / med["clean"]
        print(f"{v} {ratio:.2f}x  median {med[v] * 1e3:.1f} ms  (IQR {q[0] * 1e3:.1f}-{q[2] * 1e3:.1f} ms)  [{name}]")
        out[v] = {"median_s": med[v], "ratio": ratio, "p25_s": q[0], "p75_s": q[2], "n": len(times[v])}
    amortised = (0.75 * med["FastAT"] + 0.25 * med["ViewSwap"]) / med["clean"]
    print(f"AT+Swap {amortised:.2f}x  (amortised: FastAT on 75% of the steps, ViewSwap on 25%)  [{name}]")
    out["AT+Swap"] = {"ratio": amortised}
    return out


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--backbone",
        action="append",
        choices=["tiny-qwen3.5", "cnn", "toy"],
        help="model(s) to time; repeat the flag (default: tiny-qwen3.5, cnn and toy)",
    )
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=30, help="timed steps per variant")
    p.add_argument("--warmup", type=int, default=3, help="discarded cycles (one step of each variant) at the start")
    p.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "1")))
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    for logger in ("lightning.pytorch", "lightning.fabric"):
        import logging

        logging.getLogger(logger).setLevel(logging.ERROR)
    results = []
    for name in args.backbone or ["tiny-qwen3.5", "cnn", "toy"]:
        try:
            results.append(run_backbone(name, args))
        except (ImportError, AttributeError, NotImplementedError) as err:  # a backbone still being built
            print(f"\n== {name}: skipped ({type(err).__name__}: {err})")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
