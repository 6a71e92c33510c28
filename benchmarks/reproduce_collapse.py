"""CPU-scale reproduction of the view-collapse MECHANISM with the library's offline probes.

Matched runs (same data, same init seed, same optimiser-step budget), each probed with ViewRelianceProbe at
every validation (paper App. C: per-view one-step attack sensitivity, input-gradient share, black-out loss):

  sft         SFT for N steps (its step-K checkpoint initialises the SFT->X continuations)
  at          Direct AT (Fast-AT, l_inf, both views) for N steps
  sft_at      SFT for K steps, then Fast-AT (both views) for N-K steps
  sft_swap    SFT for K steps, then View Swap (prob 0.25) for N-K steps
  sft_atswap  SFT for K steps, then AT 75% / Swap 25% (exclusive, shared schedule) for N-K steps
  at_third    Direct AT on the third-person view only (attack-placement test)
  at_wrist    Direct AT on the wrist view only (attack-placement test)
  sft, at     repeated with a second seed (noise level)

Closed-loop success is NOT measured: at this scale (10 scripted demos, small CNN, minutes of CPU) it would be
~0 for every run and carry no information; only the offline probes are reported.

    OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl .venv/bin/python benchmarks/reproduce_collapse.py [--quick]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import lightning as L  # noqa: E402
import torch  # noqa: E402
from lightning.pytorch.callbacks import Callback, ModelCheckpoint  # noqa: E402
from lightning.pytorch.loggers import CSVLogger  # noqa: E402

from lightning_vrob.callbacks import FastATCallback, ViewRelianceProbe, ViewSwapCallback  # noqa: E402
from lightning_vrob.callbacks.view_swap import at_plus_swap  # noqa: E402
from lightning_vrob.module import MultiViewVLAModule  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KEYS = [
    ("val/loss", "val_loss"),
    ("val/probe/grad_share_third", "grad_sh3"),
    ("val/probe/blackout_dloss_third", "bo_d3"),
    ("val/probe/blackout_dloss_wrist", "bo_dw"),
    ("val/probe/blackout_share_third", "bo_sh3"),
    ("val/probe/dloss_third", "adv_d3"),
    ("val/probe/dloss_wrist", "adv_dw"),
    ("val/probe/d_mean", "d_mean"),
    ("val/probe/t_stat", "t_stat"),
]


class Recorder(Callback):
    """Keeps every validation's scalar metrics (val loss + probe) with the global step."""

    def __init__(self, step_offset: int = 0) -> None:
        self.rows: list[dict[str, float]] = []
        self.offset = step_offset

    def on_validation_end(self, trainer, pl_module):
        if trainer.sanity_checking:
            return
        m = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.is_tensor(v) and v.numel() == 1}
        m["step"] = float(trainer.global_step + self.offset)
        self.rows.append(m)


class TrainLog(Callback):
    """Mean training / adversarial / clean loss over the last run (to show the attack bites)."""

    def __init__(self) -> None:
        self.vals: dict[str, list[float]] = {}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        for k in ("train/loss", "train/at/adv_loss", "train/at/clean_loss"):
            v = trainer.callback_metrics.get(k)
            if v is not None and trainer.global_step > 0.5 * trainer.max_steps:
                self.vals.setdefault(k, []).append(float(v))


def demo_paths(cache_dir: Path, tasks: list[int], episodes_per_task: int) -> list[Path]:
    paths = sorted(cache_dir.glob("*_demo.hdf5"))
    if paths:
        return paths
    from lightning_vrob.data.generate import generate_demos  # needs the [sim] extra

    print(f"[data] no demos in {cache_dir}; generating {episodes_per_task} x {len(tasks)} scripted-expert demos")
    reports = generate_demos("libero_object", tasks, episodes_per_task, cache_dir, image_size=128)
    return [Path(r.path) for r in reports if r.path and r.kept > 0]


def build_dm(args):
    from lightning_vrob.data import MultiViewDataModule

    if args.data == "synthetic":
        from lightning_vrob.data.synthetic import write_synthetic_libero_hdf5

        p = Path(args.out) / "synthetic" / "synthetic_pick_demo.hdf5"
        p.parent.mkdir(parents=True, exist_ok=True)
        if not p.exists():
            write_synthetic_libero_hdf5(p, num_demos=10, image_size=128, seed=0)
        paths = [p]
    else:
        paths = demo_paths(Path(args.cache_dir), list(range(5)), 2)
    dm = MultiViewDataModule(
        paths=paths,
        batch_size=args.batch_size,
        num_workers=0,
        image_size=args.image_size,
        val_fraction=0.2,
        cache_in_memory=True,
        seed=0,
    )
    dm.setup("fit")
    print(
        f"[data] {len(paths)} files, train frames {len(dm.train_dataset)}, val frames {len(dm.val_dataset)}, "
        f"{args.image_size}px"
    )
    return dm


def make_module(args, seed: int, total_steps: int, init_from: str | None = None) -> MultiViewVLAModule:
    L.seed_everything(seed, workers=True)
    m = MultiViewVLAModule(
        backbone="cnn",
        image_size=args.image_size,
        hidden_size=64,
        head_mlp_dim=128,
        proprio_dim=args.proprio_dim,
        lr_backbone=args.lr,
        lr_head=args.lr,
        warmup_steps=max(total_steps // 20, 1),
    )
    if init_from:
        from lightning_vrob.recipe import load_init_weights

        load_init_weights(m, init_from)
    return m


def train_run(name, args, dm, seed, steps, extra_cbs, init_from=None, step_offset=0, save_at=None):
    run_dir = Path(args.out) / name
    module = make_module(args, seed, steps, init_from)
    L.seed_everything(seed + 1000 * (init_from is not None), workers=True)  # data order of this run
    rec, tl = Recorder(step_offset), TrainLog()
    cbs = [
        *extra_cbs,
        ViewRelianceProbe(draws=args.draws, per_draw=args.per_draw, eps=2 / 255, batch_size=32, seed=0),
        rec,
        tl,
    ]
    if save_at:
        cbs.append(
            ModelCheckpoint(
                dirpath=run_dir / "ckpt",
                save_top_k=-1,
                every_n_train_steps=save_at,
                filename="step{step:05d}",
                auto_insert_metric_name=False,
            )
        )
    trainer = L.Trainer(
        max_steps=steps,
        accelerator="cpu",
        devices=1,
        precision="32-true",
        logger=CSVLogger(run_dir, name="", version="csv"),
        callbacks=cbs,
        val_check_interval=args.val_every,
        check_val_every_n_epoch=None,
        limit_val_batches=args.val_batches,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        enable_model_summary=False,
        log_every_n_steps=5,
        enable_checkpointing=bool(save_at),
        default_root_dir=run_dir,
    )
    t0 = time.time()
    trainer.fit(module, datamodule=dm)
    wall = time.time() - t0
    means = {k: sum(v) / len(v) for k, v in tl.vals.items() if v}
    print(
        f"[{name}] {steps} steps in {wall:.0f}s; late-train means {json.dumps({k: round(v, 4) for k, v in means.items()})}",
        flush=True,
    )
    ckpt = None
    if save_at:
        c = sorted((run_dir / "ckpt").glob(f"step{save_at:05d}*.ckpt"))
        ckpt = str(c[0]) if c else None
    return {"name": name, "rows": rec.rows, "wall": wall, "train": means, "ckpt": ckpt, "seed": seed}


def fmt(v):
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


def table(run) -> str:
    head = "| step | " + " | ".join(s for _, s in KEYS) + " |"
    lines = [f"**{run['name']}** (seed {run['seed']}, {run['wall']:.0f}s)", "", head, "|" + "---|" * (len(KEYS) + 1)]
    for r in run["rows"]:
        lines.append(f"| {int(r['step'])} | " + " | ".join(fmt(r.get(k)) for k, _ in KEYS) + " |")
    return "\n".join(lines)


def plot(runs, path: Path, k_step: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2), dpi=72)
    metrics = [
        ("val/probe/grad_share_third", "input-gradient share of third view"),
        ("val/probe/blackout_dloss_third", "black-out loss increase: third"),
        ("val/probe/blackout_dloss_wrist", "black-out loss increase: wrist"),
        ("val/probe/d_mean", "d = dloss_third - dloss_wrist (2/255)"),
    ]
    for ax, (k, title) in zip(axes, metrics, strict=True):
        for run in runs:
            xs = [r["step"] for r in run["rows"] if k in r]
            ys = [r[k] for r in run["rows"] if k in r]
            ls = "--" if run["seed"] != 0 else "-"
            ax.plot(xs, ys, ls, marker="o", ms=3, label=run["name"])
        ax.axvline(k_step, color="gray", lw=0.8, ls=":")
        if "share" in k or "blackout" in k:
            ax.set_ylim(-0.05, 1.0 if "share" in k else None)
        if "share" in k:
            ax.axhline(0.5, color="k", lw=0.5)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("optimiser step")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    print(f"[plot] {path} ({path.stat().st_size // 1024} KB)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="~5 min smoke version (fewer steps, fewer runs)")
    ap.add_argument("--out", default="runs/reproduction")
    ap.add_argument("--cache-dir", default=str(Path("~/.cache/lightning_vrob/demos/libero_object_128px").expanduser()))
    ap.add_argument("--data", choices=["libero", "synthetic"], default="libero")
    ap.add_argument("--steps", type=int, default=None, help="total optimiser steps per run (N)")
    ap.add_argument("--sft-frac", type=float, default=0.4, help="K/N for the SFT->X continuations")
    ap.add_argument("--eps", type=float, default=8.0, help="Fast-AT l_inf budget in 1/255 units")
    ap.add_argument(
        "--proprio-dim",
        type=int,
        default=0,
        help="proprio fed to the head; 0 (default) so the policy must act from the views",
    )
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--per-draw", type=int, default=32)
    ap.add_argument("--val-batches", type=int, default=4)
    ap.add_argument("--runs", default=None, help="comma list to run a subset")
    ap.add_argument("--plot", default=str(REPO / "docs/img/reproduction_curves.png"))
    ap.add_argument("--replot", action="store_true", help="only redraw the plot from <out>/runs.json")
    args = ap.parse_args(argv)
    if args.replot:
        runs = json.loads((Path(args.out) / "runs.json").read_text())
        k0 = min((int(r["rows"][0]["step"]) for r in runs if r["name"].startswith("sft_") and r["rows"]), default=0)
        plot(runs, Path(args.plot), k0)
        return 0
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")) or 1)
    n = args.steps or (100 if args.quick else 300)
    k = int(round(args.sft_frac * n))
    args.val_every = max(n // (4 if args.quick else 6), 1)
    if k % args.val_every:
        k = (k // args.val_every) * args.val_every or args.val_every
    eps = args.eps / 255
    ramp = max(n // 10, 1)
    all_runs = ["sft", "at", "sft_at", "sft_swap", "sft_atswap", "at_third", "at_wrist", "sft_s1", "at_s1"]
    if args.quick:
        all_runs = ["sft", "at", "sft_swap", "sft_atswap"]
    wanted = args.runs.split(",") if args.runs else all_runs
    Path(args.out).mkdir(parents=True, exist_ok=True)
    print(
        f"[setup] N={n} steps, K={k} SFT steps for continuations, val every {args.val_every}, eps={args.eps}/255, "
        f"ramp {ramp}, batch {args.batch_size}, runs {wanted}",
        flush=True,
    )
    t_all = time.time()
    dm = build_dm(args)

    def at_cb(views="both", prob=1.0):
        return FastATCallback(eps=eps, norm="linf", views=views, prob=prob, ramp_steps=ramp, log_clean_loss=True)

    runs = []
    sft = train_run("sft", args, dm, 0, n, [], save_at=k)
    runs.append(sft)
    for name in wanted:
        if name == "sft":
            continue
        if name == "at":
            runs.append(train_run("at", args, dm, 0, n, [at_cb()]))
        elif name == "at_third":
            runs.append(train_run("at_third", args, dm, 0, n, [at_cb("third")]))
        elif name == "at_wrist":
            runs.append(train_run("at_wrist", args, dm, 0, n, [at_cb("wrist")]))
        elif name == "sft_s1":
            runs.append(train_run("sft_s1", args, dm, 1, n, []))
        elif name == "at_s1":
            runs.append(train_run("at_s1", args, dm, 1, n, [at_cb()]))
        elif name == "sft_at":
            runs.append(train_run("sft_at", args, dm, 0, n - k, [at_cb()], init_from=sft["ckpt"], step_offset=k))
        elif name == "sft_swap":
            runs.append(
                train_run(
                    "sft_swap",
                    args,
                    dm,
                    0,
                    n - k,
                    [ViewSwapCallback(prob=0.25, schedule_seed=0)],
                    init_from=sft["ckpt"],
                    step_offset=k,
                )
            )
        elif name == "sft_atswap":
            cbs = at_plus_swap(0.75, eps=eps, norm="linf", views="both", ramp_steps=0, log_clean_loss=True)
            runs.append(train_run("sft_atswap", args, dm, 0, n - k, cbs, init_from=sft["ckpt"], step_offset=k))
        else:
            raise SystemExit(f"unknown run {name!r}")
    # the continuations start from the SFT step-K point: prepend it to their curves
    k_row = next((r for r in sft["rows"] if int(r["step"]) == k), None)
    for run in runs:
        if run["name"].startswith("sft_") and run["name"] != "sft_s1" and k_row:
            run["rows"].insert(0, dict(k_row))
    total = time.time() - t_all

    out = Path(args.out)
    md = [
        f"N={n}, K={k}, eps={args.eps}/255 (Fast-AT l_inf), probe eps 2/255, {args.draws}x{args.per_draw} probe "
        f"frames, image {args.image_size}px, batch {args.batch_size}, lr {args.lr}; total wall {total:.0f}s",
        "",
    ]
    for run in runs:
        t = table(run)
        print("\n" + t, flush=True)
        md += [t, ""]
        tr = run["train"]
        if "train/at/adv_loss" in tr:
            line = (
                f"late-train AT: adv_loss {tr['train/at/adv_loss']:.4f} vs clean_loss "
                f"{tr.get('train/at/clean_loss', float('nan')):.4f}"
            )
            print(line)
            md += [line, ""]
    # final-checkpoint summary
    summ = [["run", "seed", "steps", *[s for _, s in KEYS]]]
    for run in runs:
        last = run["rows"][-1] if run["rows"] else {}
        summ.append([run["name"], run["seed"], int(last.get("step", 0)), *[fmt(last.get(kk)) for kk, _ in KEYS]])
    with open(out / "summary.csv", "w", newline="") as f:
        csv.writer(f).writerows(summ)
    stab = ["| " + " | ".join(map(str, summ[0])) + " |", "|" + "---|" * len(summ[0])]
    stab += ["| " + " | ".join(map(str, r)) + " |" for r in summ[1:]]
    print("\nFINAL (last checkpoint of each run)\n" + "\n".join(stab))
    (out / "summary.md").write_text("\n".join(md + ["## Final", "", *stab, ""]))
    (out / "runs.json").write_text(json.dumps(runs, indent=1, default=str))
    plot(runs, Path(args.plot), k)
    print(f"[done] total wall {total:.0f}s; outputs in {out}")


if __name__ == "__main__":
    sys.exit(main())
