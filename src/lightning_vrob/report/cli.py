"""The ``vrob-report`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lightning_vrob.metrics import DEFAULT_SUFFICIENT_RATIO
from lightning_vrob.report.build import build_tables, write_report
from lightning_vrob.report.loading import load_runs
from lightning_vrob.report.probe import PROBE_METRICS

__all__ = ["build_parser", "main", "parse_across_seeds", "parse_at_views"]


def parse_at_views(items: Sequence[str] | None) -> dict[str, str]:
    """``["sft=none", "third_at=third"]`` -> ``{"sft": "none", "third_at": "third"}``.

    Raises:
        ValueError: an item is not ``NAME=VIEWS`` or names a run twice.

    Example:
        >>> parse_at_views(["a=third", "b=wrist"])
        {'a': 'third', 'b': 'wrist'}
    """
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, tag = item.partition("=")
        if not sep or not name or not tag:
            raise ValueError(f"--at-views: expected NAME=VIEWS (e.g. third_at=third), got {item!r}")
        if name in out:
            raise ValueError(f"--at-views: run {name!r} is tagged twice")
        out[name] = tag
    return out


def parse_across_seeds(items: Sequence[str] | None) -> dict[str, list[tuple[str, str]]]:
    """``["swap=swap_s0:sft_s0,swap_s1:sft_s1"]`` -> ``{"swap": [("swap_s0", "sft_s0"), ("swap_s1", "sft_s1")]}``.

    Raises:
        ValueError: an item is not ``METHOD=RUN:BASELINE[,RUN:BASELINE...]`` or names a method twice.

    Example:
        >>> parse_across_seeds(["at=at_s0:sft_s0,at_s1:sft_s1"])
        {'at': [('at_s0', 'sft_s0'), ('at_s1', 'sft_s1')]}
    """
    out: dict[str, list[tuple[str, str]]] = {}
    for item in items or []:
        method, sep, rest = item.partition("=")
        pairs = [p.partition(":") for p in rest.split(",")] if rest else []
        if not sep or not method or not pairs or any(not r or not s or not b for r, s, b in pairs):
            raise ValueError(
                f"--across-seeds: expected METHOD=RUN:BASELINE[,RUN:BASELINE...] (e.g. swap=swap_s0:sft_s0,"
                f"swap_s1:sft_s1), got {item!r}"
            )
        if method in out:
            raise ValueError(f"--across-seeds: method {method!r} is given twice")
        out[method] = [(r, b) for r, _, b in pairs]
    return out


def build_parser() -> argparse.ArgumentParser:
    """The ``vrob-report`` argument parser."""
    p = argparse.ArgumentParser(
        prog="vrob-report",
        description=(
            "Paper-style tables from run directories: Table 1 (Original / Camera / Robot / Language / Light / "
            "Background / Noise / Layout / Total), Table 3 (black-out, gray-out and blur of each view, collapse "
            "index, regime), Table 7 (attack placement, every checkpoint), deltas and exact McNemar p-values against "
            "a baseline, the offline probe against the closed-loop reliance (Spearman rank correlation), reliance "
            "maps and per-checkpoint curves. Every success rate is printed with its 95 % Wilson interval and n. Each "
            "run directory is searched recursively for rollout JSONL files (one episode per line: suite, task_id, "
            "init_state, condition, seed, success, steps, wall_s, error, global_step; a summary.json beside it or "
            "an epoch=E-step=S folder gives the step), Lightning CSVLogger metrics.csv files and the recipe's "
            "config.json. Total pools every LIBERO-Plus-axis rollout (not the mean of the axes)."
        ),
        epilog="Example: vrob-report runs/sft runs/direct_at --baseline sft --out report/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (searched recursively)")
    p.add_argument(
        "--names",
        nargs="+",
        metavar="NAME",
        default=None,
        help="run names, one per RUN_DIR (default: the directory names)",
    )
    p.add_argument(
        "--baseline",
        metavar="NAME",
        default=None,
        help="run name to compute deltas (pp) and paired exact McNemar p-values against (e.g. the SFT run)",
    )
    p.add_argument(
        "--step",
        type=int,
        default=None,
        help="training step (global_step) of the checkpoint to tabulate (default: each run's latest)",
    )
    p.add_argument(
        "--suites",
        nargs="+",
        metavar="SUITE",
        default=None,
        help="only count rollouts of these suites (e.g. libero_object)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="write table.md, table.csv, interventions.csv, placement.csv, deltas.csv, pvalues.csv, clustered.csv, "
        "seeds.csv, probe_rollout.csv, probe_correlation.csv, probe_correlation_graded.csv, reliance_map.png, "
        "maps/<run>.png, success_profile.png, curves.png, probe_scatter.png here (those the runs have data for)",
    )
    p.add_argument("--no-plots", action="store_true", help="with --out: skip the PNG plots")
    p.add_argument(
        "--keep-duplicates",
        action="store_true",
        help="count an episode recorded twice (same spec and global_step) twice",
    )
    p.add_argument(
        "--sufficient-ratio",
        type=float,
        default=DEFAULT_SUFFICIENT_RATIO,
        help="fraction of clean success a single view must keep to count as sufficient, for the "
        f"regime (default: {DEFAULT_SUFFICIENT_RATIO})",
    )
    p.add_argument(
        "--at-views",
        nargs="+",
        metavar="NAME=VIEWS",
        default=None,
        help="tags of the attack-placement table, e.g. third_at=third wrist_at=wrist sft=none (default: the "
        "at.enabled / at.views of each run's config.json, else 'unknown')",
    )
    p.add_argument(
        "--across-seeds",
        nargs="+",
        metavar="METHOD=RUN:BASELINE,...",
        default=None,
        help="compare a training procedure with its baseline over seeds, one RUN:BASELINE pair per seed (e.g. "
        "swap=swap_s0:sft_s0,swap_s1:sft_s1,swap_s2:sft_s2): mean difference with a Student-t interval over seeds "
        "and the pooled paired test (seeds.csv)",
    )
    p.add_argument(
        "--probe-metrics",
        nargs="+",
        metavar="METRIC",
        default=list(PROBE_METRICS),
        help="CSV-logged probe metrics to correlate with the closed-loop reliance (S(blackout_wrist) - "
        f"S(blackout_third)) / S(clean) over all checkpoints (default: {' '.join(PROBE_METRICS)})",
    )
    p.add_argument(
        "--resamples",
        type=int,
        default=2000,
        help="paired-bootstrap resamples of the collapse-index interval (default: 2000)",
    )
    p.add_argument("--quiet", action="store_true", help="do not print the Markdown tables")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vrob-report``; returns the exit code (argument and input errors exit with code 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0.0 < args.sufficient_ratio <= 1.0:
        parser.error(f"--sufficient-ratio: expected a number in (0, 1], got {args.sufficient_ratio}")
    if args.resamples < 1:
        parser.error(f"--resamples: expected a positive int, got {args.resamples}")
    try:
        at_views = parse_at_views(args.at_views)
        across_seeds = parse_across_seeds(args.across_seeds)
        runs = load_runs(args.run_dirs, args.names, dedupe=not args.keep_duplicates)
        if args.suites:
            runs = [r.filter_suites(args.suites) for r in runs]
        names = [r.name for r in runs]
        if args.baseline is not None and args.baseline not in names:
            raise ValueError(f"--baseline: no run named {args.baseline!r}; the runs are {names}")
        unknown = sorted(set(at_views) - set(names))
        if unknown:
            raise ValueError(f"--at-views: no run named {unknown}; the runs are {names}")
        unknown = sorted({n for pairs in across_seeds.values() for pair in pairs for n in pair} - set(names))
        if unknown:
            raise ValueError(f"--across-seeds: no run named {unknown}; the runs are {names}")
        options = {
            "baseline": args.baseline,
            "step": args.step,
            "sufficient_ratio": args.sufficient_ratio,
            "at_views": at_views,
            "probe_metrics": args.probe_metrics,
            "resamples": args.resamples,
            "across_seeds": across_seeds or None,
        }
        if args.out is not None:
            written = write_report(runs, args.out, plots=not args.no_plots, **options)
            md = written["table.md"].read_text(encoding="utf-8").rstrip("\n")
        else:
            md = build_tables(runs, **options).markdown()
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    if not args.quiet:
        print(md)
    if args.out is not None:
        print(f"wrote {', '.join(sorted(written))} to {args.out}", file=sys.stderr)
    return 0
