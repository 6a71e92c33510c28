"""GPU check: the full-size Qwen3.5-0.8B architecture with LoRA and the OFT head, timed as the paper trains it.

    python benchmarks/gpu_check.py                    # CUDA: Qwen3.5-0.8B sizes, random init, bf16-mixed, batch 32
    python benchmarks/gpu_check.py --cpu-full         # CPU: Qwen3.5-0.8B sizes, random init, fp32, batch 2, few steps
    python benchmarks/gpu_check.py --tiny             # CPU smoke run: the tiny Qwen3.5 config, fp32, small batch
    python benchmarks/gpu_check.py --count-only       # parameter counts and checkpoint sizes only (meta device)

The model is :func:`lightning_vrob.backbones.tiny.qwen3_5_0_8b_config` (Qwen3.5-0.8B's sizes; see that module for
where each number comes from) built with random weights (the real ones are on the hub only), the paper's LoRA
(r 32, alpha 64, dropout 0.05, the 11 names) and the OFT head, inside a ``MultiViewVLAModule``. It prints

- parameter counts (frozen base, LoRA, head) and the checkpoint size they imply, full vs lean;
- the clean training-step time and the FastAT/clean and ViewSwap/clean ratios, the variants alternating step by
  step in one ``Trainer.fit`` (``benchmarks/callbacks.py``'s harness; FastAT l_inf 1/255 and ViewSwap on every
  step, the worst case);
- peak GPU memory of each variant at the batch size (default 32, two 224 px views resized to 256 inside);
- the latency of one policy call (``predict_action_chunk``) at the batch sizes the rollout runner sends.

``--cpu-full`` is the full-size model where no GPU is: the same build and harness on the CPU in fp32, at batch 2
(two 224 px views), 1 warm-up cycle + 2 timed steps per variant and policy calls at batch 1 and 2 (1 warm-up call +
3 timed each) by default. On cores shared with other jobs give ``--threads 1`` (on 2 cores a 2-thread run at load 2-7
took 4.1x the wall time of a 1-thread run at load 3-4; ``benchmarks/results/cpu_full_size.json`` is the latter). Instead of
GPU memory it reports the process's peak RSS (``ru_maxrss``) after each stage, and it adds a lean checkpoint round
trip: the trained module's checkpoint is written (its size and time), a fresh module is built from the same seed and
loaded from it with ``MultiViewVLAModule.load_from_checkpoint``, and the max abs difference of the two modules'
action chunks on one batch-2 input is reported (0 expected). Every mode's results carry the torch / transformers
versions, the commit, the CPU count and torch's thread count.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import lightning as L  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402


def _harness() -> Any:
    """``benchmarks/callbacks.py`` (the step-alternating timing harness), imported by path under a private name."""
    spec = importlib.util.spec_from_file_location("_vrob_bench_callbacks", Path(__file__).with_name("callbacks.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def build_backbone(tiny: bool, image_size: int, device: torch.device | str) -> tuple[Any, list[str]]:
    """Qwen3.5 (0.8B sizes, or the tiny config) with the paper's LoRA, random init from seed 0, on ``device``.

    The same seed gives the same frozen base, so a lean checkpoint of one build loads into another.
    """
    from lightning_vrob.backbones.hf_vlm import HFVLMBackbone
    from lightning_vrob.backbones.lora import apply_lora
    from lightning_vrob.backbones.tiny import qwen3_5_0_8b_config, tiny_qwen3_5_config
    from lightning_vrob.backbones.tokenizer import load_qwen_tokenizer

    config = tiny_qwen3_5_config() if tiny else qwen3_5_0_8b_config()
    tokenizer = load_qwen_tokenizer()
    torch.manual_seed(0)
    with torch.device(device):  # initialise the weights where they will live (no 3.4 GB CPU copy)
        backbone = HFVLMBackbone.from_config(config, tokenizer, image_size=image_size, num_queries=8)
        lora_modules = apply_lora(backbone)
    return backbone, lora_modules


def build_module(tiny: bool, image_size: int, device: torch.device | str) -> Any:
    """The policy: :func:`build_backbone` + OFT head in a ``MultiViewVLAModule``, built on ``device``."""
    from lightning_vrob.module import MultiViewVLAModule

    backbone, lora_modules = build_backbone(tiny, image_size, device)
    with torch.device(device):
        module = MultiViewVLAModule(backbone_module=backbone, head="oft", image_size=image_size, warmup_steps=0)
    module.lora_modules = lora_modules
    return module


def peak_rss_gib() -> float:
    """Peak resident set size of this process so far (``ru_maxrss``: KiB on Linux, bytes on macOS), in GiB."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (2**30 if sys.platform == "darwin" else 2**20)


def environment() -> dict[str, Any]:
    """Versions, commit, CPU count and torch's thread count, recorded with every result."""
    import transformers

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
            ).stdout.strip()
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, None
    return {
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "python": sys.version.split()[0],
        "commit": commit,
        "tracked_files_modified": dirty,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def count_report(module: Any) -> dict[str, Any]:
    """Parameter counts and the checkpoint sizes they imply (AdamW keeps two fp32 moments per trainable value)."""
    frozen = sum(p.numel() for p in module.parameters() if not p.requires_grad)
    lora = sum(p.numel() for n, p in module.backbone.named_parameters() if "lora_" in n)
    head = sum(p.numel() for p in module.head.parameters())
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    optim = 2 * 4 * trainable
    gb = 1e9
    return {
        "frozen": frozen,
        "lora": lora,
        "lora_modules": len(module.lora_modules),
        "head": head,
        "trainable": trainable,
        "ckpt_full_fp32_gb": (4 * (frozen + trainable) + optim) / gb,
        "ckpt_full_bf16_base_gb": (2 * frozen + 4 * trainable + optim) / gb,
        "ckpt_lean_gb": (4 * trainable + optim) / gb,
    }


def _print_counts(c: dict[str, Any], name: str) -> None:
    print(
        f"{name}: {c['frozen'] / 1e6:.1f}M frozen + {c['trainable'] / 1e6:.2f}M trainable "
        f"(LoRA {c['lora'] / 1e6:.2f}M on {c['lora_modules']} modules, OFT head {c['head'] / 1e6:.2f}M, queries)"
    )
    print(
        f"checkpoint (weights + AdamW moments): full {c['ckpt_full_fp32_gb']:.2f} GB with an fp32 base, "
        f"{c['ckpt_full_bf16_base_gb']:.2f} GB with a bf16 base; lean {c['ckpt_lean_gb'] * 1e3:.0f} MB"
    )


def time_training(
    module: Any, args: argparse.Namespace, device: torch.device, save_to: Path | None = None
) -> dict[str, Any]:
    """Clean / FastAT / ViewSwap step times (alternating) and each variant's peak GPU memory.

    With ``save_to``, the trainer then writes its checkpoint there (the module's default, lean) and the result
    gets ``checkpoint_save_s``.
    """
    h = _harness()
    cuda = device.type == "cuda"

    class AlternateWithMemory(h.Alternate):
        """The harness's alternation, plus the peak allocated CUDA memory of each variant's steps."""

        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            self.peak: dict[str, int] = dict.fromkeys(self.names, 0)

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):  # type: ignore[override]
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
            super().on_train_batch_start(trainer, pl_module, batch, batch_idx)

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):  # type: ignore[override]
            if cuda:
                torch.cuda.synchronize()  # the timed interval ends when the GPU is done
                self.peak[self._current] = max(self.peak[self._current], torch.cuda.max_memory_allocated())
            super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)

    hp = module.hparams
    sample = h.make_sample(args.view_size, hp.chunk_len, hp.action_dim, hp.proprio_dim)
    n_steps = (args.steps + args.warmup) * len(h.VARIANTS)
    loader = DataLoader(h.FixedBatches(sample, args.batch_size * n_steps), batch_size=args.batch_size)
    alt = AlternateWithMemory({v: h.callbacks_for(v) for v in h.VARIANTS}, args.warmup)
    trainer = L.Trainer(
        accelerator="gpu" if cuda else "cpu",
        devices=1,
        precision=args.precision,
        max_steps=n_steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=[alt],
    )
    trainer.fit(module, loader)
    med = {v: statistics.median(t) for v, t in alt.times.items()}
    out = {
        "clean_step_s": med["clean"],
        "fastat_ratio": med["FastAT"] / med["clean"],
        "viewswap_ratio": med["ViewSwap"] / med["clean"],
        "median_s": med,
        "step_times_s": alt.times,
        "timed_steps": {v: len(t) for v, t in alt.times.items()},
        "peak_gib": {v: b / 2**30 for v, b in alt.peak.items()} if cuda else None,
    }
    if save_to is not None:
        t0 = time.perf_counter()
        trainer.save_checkpoint(save_to)
        out["checkpoint_save_s"] = time.perf_counter() - t0
    return out


def checkpoint_round_trip(module: Any, path: Path, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """Load the lean checkpoint at ``path`` into a fresh build (same seed) and compare its action chunks.

    The reference chunk comes from ``module`` (the one that wrote ``path``) on a fixed batch-2 input; the fresh
    module is ``MultiViewVLAModule.load_from_checkpoint(path, backbone_module=<a new build_backbone>)``.
    """
    from lightning_vrob.module import LEAN_KEY, MultiViewVLAModule

    g = torch.Generator().manual_seed(1234)
    views = {v: torch.rand(2, 3, args.view_size, args.view_size, generator=g) for v in ("third", "wrist")}
    proprio = torch.rand(2, module.hparams.proprio_dim, generator=g)
    instruction = ["put the black bowl on the plate", "open the top drawer of the cabinet"]
    module = module.to(device).eval()
    want = module.predict_action_chunk(views, instruction, proprio).cpu()
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    lean = ckpt.get(LEAN_KEY) or {}
    saved_numel = sum(int(t.numel()) for t in ckpt["state_dict"].values())
    del ckpt
    t0 = time.perf_counter()
    backbone, _ = build_backbone(args.tiny, args.image_size, device)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fresh = MultiViewVLAModule.load_from_checkpoint(path, map_location=device, backbone_module=backbone)
    load_s = time.perf_counter() - t0
    got = fresh.to(device).eval().predict_action_chunk(views, instruction, proprio).cpu()
    del fresh, backbone
    return {
        "checkpoint_bytes": path.stat().st_size,
        "lean": bool(lean),
        "state_dict_numel": saved_numel,
        "omitted_numel": lean.get("omitted_numel"),
        "reload_build_s": build_s,
        "reload_load_s": load_s,
        "reload_max_abs_diff": (got - want).abs().max().item(),
        "chunk_shape": list(want.shape),
    }


def policy_latency(module: Any, args: argparse.Namespace, device: torch.device) -> dict[str, dict[int, float]]:
    """Median seconds of one ``predict_action_chunk`` call per policy batch size (the runner's batched call).

    ``"fp32"`` is how the rollout runner calls the policy (``torch.no_grad()``, no autocast, fp32 weights);
    ``"bf16"`` adds a bf16 autocast around it (CUDA only), what an evaluation under ``bf16-mixed`` could use.
    """
    module = module.to(device).eval()  # Lightning's teardown moved it back to the CPU after fit
    modes = ["fp32", "bf16"] if device.type == "cuda" else ["fp32"]
    out: dict[str, dict[int, float]] = {m: {} for m in modes}
    for b in args.policy_batches:
        g = torch.Generator().manual_seed(b)
        views = {
            v: torch.rand(b, 3, args.view_size, args.view_size, generator=g).to(device) for v in ("third", "wrist")
        }
        proprio = torch.rand(b, module.hparams.proprio_dim, generator=g).to(device)
        instruction = ["put the black bowl on the plate"] * b
        for mode in modes:

            def call(views=views, proprio=proprio, instruction=instruction, bf16=mode == "bf16") -> None:
                with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                    module.predict_action_chunk(views, instruction, proprio)
                if device.type == "cuda":
                    torch.cuda.synchronize()

            for _ in range(getattr(args, "policy_warmup", 2)):
                call()
            times = []
            for _ in range(args.policy_repeats):
                t0 = time.perf_counter()
                call()
                times.append(time.perf_counter() - t0)
            out[mode][b] = statistics.median(times)
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with each mode's defaults filled in (CUDA full size, ``--cpu-full``, ``--tiny``)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--tiny", action="store_true", help="the tiny Qwen3.5 config (CPU smoke run) instead of 0.8B")
    mode.add_argument(
        "--cpu-full",
        action="store_true",
        help="the 0.8B sizes on the CPU in fp32: batch 2, 1 warm-up cycle + 2 timed steps per variant, policy "
        "batches 1,2 (1 warm-up call each), peak RSS and a lean checkpoint round trip",
    )
    p.add_argument("--count-only", action="store_true", help="build on the meta device, print counts, exit")
    p.add_argument("--device", default=None, help="default: cuda if available, else cpu (--cpu-full: cpu)")
    p.add_argument("--precision", default=None, help="default: bf16-mixed on CUDA, 32 on CPU")
    p.add_argument(
        "--batch-size", type=int, default=None, help="default: 32 (the paper's per-GPU batch); --tiny: 4; --cpu-full: 2"
    )
    p.add_argument("--view-size", type=int, default=None, help="raw view side (default 224; --tiny: 64)")
    p.add_argument("--image-size", type=int, default=None, help="backbone input side (default 256; --tiny: 64)")
    p.add_argument(
        "--steps", type=int, default=None, help="timed steps per variant (default 10; --tiny, --cpu-full: 2)"
    )
    p.add_argument("--warmup", type=int, default=None, help="untimed cycles first (default 2; --tiny, --cpu-full: 1)")
    p.add_argument(
        "--policy-batches", default=None, help="policy-call batch sizes (default 1,8,32; --tiny: 1,4; --cpu-full: 1,2)"
    )
    p.add_argument(
        "--policy-repeats",
        type=int,
        default=None,
        help="timed calls per batch size (default 20; --tiny, --cpu-full: 3)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's own)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    tiny, cpu_full = args.tiny, args.cpu_full
    if cpu_full and args.count_only:
        p.error("--cpu-full: not with --count-only (the counts are the same as the CUDA mode's)")
    if cpu_full and args.device not in (None, "cpu"):
        p.error(f"--cpu-full: runs on the CPU, got --device {args.device}")
    small = tiny or cpu_full  # the CPU runs: few steps and calls
    args.device = "cpu" if cpu_full else args.device
    args.batch_size = args.batch_size or (4 if tiny else 2 if cpu_full else 32)
    args.view_size = args.view_size or (64 if tiny else 224)
    args.image_size = args.image_size or (64 if tiny else 256)
    args.steps = args.steps or (2 if small else 10)
    args.warmup = args.warmup if args.warmup is not None else (1 if small else 2)
    batches = args.policy_batches or ("1,4" if tiny else "1,2" if cpu_full else "1,8,32")
    args.policy_batches = [int(b) for b in batches.split(",")]
    args.policy_repeats = args.policy_repeats or (3 if small else 20)
    args.policy_warmup = 1 if cpu_full else 2  # untimed calls per batch size (one 0.8B call on a CPU: ~20 s)
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    wall0 = time.perf_counter()
    args = parse_args(argv)
    tiny = args.tiny
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    name = "tiny Qwen3.5" if tiny else "Qwen3.5-0.8B architecture (random init)"
    warnings.filterwarnings("ignore")
    for logger in ("lightning.pytorch", "lightning.fabric", "transformers"):
        logging.getLogger(logger).setLevel(logging.ERROR)

    if args.count_only:
        module = build_module(tiny, args.image_size, "meta")
        counts = count_report(module)
        _print_counts(counts, name)
        result: dict[str, Any] = {"model": name, "counts": counts, "environment": environment()}
    else:
        device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        args.precision = args.precision or ("bf16-mixed" if device.type == "cuda" else "32")
        where = (
            torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
        )
        env = environment()
        print(f"== {name} on {where}, {args.precision}, torch {torch.__version__}, commit {env['commit']}")
        rss: dict[str, float] = {}
        t0 = time.perf_counter()
        module = build_module(tiny, args.image_size, device)
        build_s = time.perf_counter() - t0
        rss["after_build"] = peak_rss_gib()
        print(f"built in {build_s:.1f} s (peak RSS {rss['after_build']:.2f} GiB)", flush=True)
        counts = count_report(module)
        _print_counts(counts, name)
        tmp = tempfile.TemporaryDirectory(prefix="vrob_gpu_check_") if args.cpu_full else None
        ckpt_path = Path(tmp.name) / "lean.ckpt" if tmp is not None else None
        train = time_training(module, args, device, save_to=ckpt_path)
        rss["after_training"] = peak_rss_gib()
        print(
            f"clean step {train['clean_step_s'] * 1e3:.1f} ms (batch {args.batch_size}, two {args.view_size} px views "
            f"-> {args.image_size} px, median of {train['timed_steps']['clean']}); FastAT/clean "
            f"{train['fastat_ratio']:.2f}x, ViewSwap/clean {train['viewswap_ratio']:.2f}x"
        )
        print(
            "median step: "
            + ", ".join(f"{v} {t:.2f} s" for v, t in train["median_s"].items())
            + "; every step: "
            + "; ".join(f"{v} " + " ".join(f"{t:.2f}" for t in ts) for v, ts in train["step_times_s"].items())
        )
        if train["peak_gib"] is not None:
            print("peak memory: " + ", ".join(f"{v} {g:.2f} GiB" for v, g in train["peak_gib"].items()))
        else:
            print(f"peak memory: GPU not used; peak RSS after training {rss['after_training']:.2f} GiB", flush=True)
        latency = policy_latency(module, args, device)
        rss["after_policy_calls"] = peak_rss_gib()
        for mode, per_batch in latency.items():
            print(f"policy call ({mode}): " + ", ".join(f"batch {b} {t * 1e3:.1f} ms" for b, t in per_batch.items()))
        result = {
            "model": name,
            "device": where,
            "precision": args.precision,
            "batch_size": args.batch_size,
            "view_size": args.view_size,
            "image_size": args.image_size,
            "warmup_cycles": args.warmup,
            "build_s": build_s,
            "counts": counts,
            **train,
            "policy_latency_s": {m: {str(b): t for b, t in d.items()} for m, d in latency.items()},
            "policy_repeats": args.policy_repeats,
            "policy_warmup_calls": args.policy_warmup,
        }
        if ckpt_path is not None and tmp is not None:
            rt = checkpoint_round_trip(module, ckpt_path, args, device)
            tmp.cleanup()
            rss["after_reload"] = peak_rss_gib()
            print(
                f"lean checkpoint: {rt['checkpoint_bytes'] / 1e6:.1f} MB written in "
                f"{train['checkpoint_save_s']:.1f} s; "
                f"fresh build {rt['reload_build_s']:.1f} s + load_from_checkpoint {rt['reload_load_s']:.1f} s; "
                f"action chunk {rt['chunk_shape']} max abs diff vs the trained module {rt['reload_max_abs_diff']:.3g}"
            )
            result["checkpoint"] = rt
        result["peak_rss_gib"] = rss
        print("peak RSS: " + ", ".join(f"{k} {g:.2f} GiB" for k, g in rss.items()))
        env["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
        result["wall_s"] = time.perf_counter() - wall0
        result["environment"] = env
        print(f"wall {result['wall_s']:.0f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
