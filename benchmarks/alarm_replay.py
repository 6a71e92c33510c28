"""Would :class:`~lightning_vrob.callbacks.collapse_alarm.CollapseAlarm` have warned of the v2 study's collapses?

Issue 27, item 6. For every run of the v2 closed-loop study (``benchmarks/results/collapse_study/<run>/``) this
replays the alarm over the probe shares the run logged at each validation (``csv/metrics.csv``) with
:func:`~lightning_vrob.callbacks.collapse_alarm.replay_alarm` (the callback's own decision code) and compares where
it fires with where the closed loop says the policy stopped needing both views (``eval/step=<S>/*.jsonl``).

Probe side. A live alarm decides at each validation (every 1,000 steps here), not on the probe ``ViewRelianceProbe``
runs once before training (``at_start``, the CSV's step-0 row): that row is left out. Lightning writes validation
metrics at ``global_step - 1`` (its logging step is advanced after the validation), so a CSV row at step ``s`` is
the validation the alarm sees at ``global_step = s + 1``, the weights of the checkpoint ``step=<s + 1>`` (the
records agree: SFT->Swap seed 0's step-0 probe, run on SFT seed 0's step-2,000 checkpoint, equals SFT seed 0's row
at step 1,999 to float32 precision).
SFT->X runs train in their own trainer from the SFT checkpoint at step K: their validations are at K + 1,000 ...
(global steps; K from ``config.json``), and a live alarm in that trainer starts with an empty streak.

Closed-loop side. At each evaluated checkpoint (2,000 / 4,000 / 5,000; gray only at 5,000) the regime of
:func:`lightning_vrob.metrics.regime` (default ``sufficient_ratio``) over the success rates clean / blackout_third /
blackout_wrist, and over clean / gray_third / gray_wrist where gray was rolled out (``--families``; add
``substitution`` for clean / swap_third / swap_wrist). A run *collapsed* when any of these regimes is not
``both_needed`` at some checkpoint; its *crossing* is the first such checkpoint; the direction is the dominant view
(``wrist_dominant`` -> ``wrist``). The true crossing lies between the previous evaluation of that
condition family and the crossing (the window); leads are measured to the crossing, so they are upper bounds.

Classes per run and setting: **hit** (fired in the collapse's direction at or before the crossing; lead =
crossing - first firing, in steps), **late** (first such firing after the crossing; lead negative), **miss**
(collapsed, never fired in that direction), **false alarm** (fired, never collapsed), **correct rejection**. The
single-view controls (one view black on every training step) are one-view policies by construction, rolled out
under one condition only, so no regime is computed for them: they are reported apart, as fired or not.

Settings (every one tried is reported):

- ``default``: the callback's defaults (band [0.2, 0.8], patience 3, require "any").
- ``patience1`` (recommended): band [0.2, 0.8], patience 1. Rule: the default patience asks the imbalance to
  outlast the first ~1k noisy training steps (the callback's docstring); at this cadence one validation is 1,000
  steps, so patience = ceil(1000 / validation interval) = 1.
- ``patience1_all``: as ``patience1`` with require "all" (both shares must agree), the stricter reading.
- ``sft_band`` / ``sft_band_p1``: the band the three from-scratch SFT runs (never collapsed) span over all their
  validations and both shares, rounded outward to 0.01, with patience 3 / 1. The SFT runs are in-sample for
  these two (no false alarm on them by construction).
- ``reference`` / ``reference_p1``: per-monitor bands read off the same seed's SFT run *of the replayed study*
  with :func:`~lightning_vrob.callbacks.collapse_alarm.reference_bands` (ratio 0.5: a share must fall to half the
  reference's smallest), patience 3 / 1. Added after the v2 and v3 replays above had shown that a fixed band does
  not carry over between encoders, with every curve of both studies seen: no run is out of sample for them, and
  each SFT run is its own reference (quiet by construction).

    .venv/bin/python benchmarks/alarm_replay.py   # writes benchmarks/results/alarm_replay/{replay.json,table.md}
    .venv/bin/python benchmarks/alarm_replay.py --study benchmarks/results/collapse_study_v3_mobilenet \
        --families blackout gray substitution --out benchmarks/results/alarm_replay_v3
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from lightning_vrob.callbacks.collapse_alarm import reference_bands, replay_alarm  # noqa: E402
from lightning_vrob.metrics import DEFAULT_SUFFICIENT_RATIO, POOLED, regime, success_stats  # noqa: E402

STUDY = REPO / "benchmarks" / "results" / "collapse_study"
OUT = REPO / "benchmarks" / "results" / "alarm_replay"
MONITORS = ("val/probe/grad_share_third", "val/probe/blackout_share_third")
SFT_RUNS = ("sft_s0", "sft_s1", "sft_s2")  # from scratch, both_needed at every checkpoint: the band's reference
CONTROLS = {"only_wrist_s0": "wrist", "only_third_s0": "third"}  # the view each one is trained to use alone
# The removal kinds a regime is read under; --families picks them (default: black-out and gray, the v2 rule). The
# substitution (the view replaced by the same camera's frame of another episode) is the in-distribution removal.
FAMILIES = {
    "blackout": ("blackout_third", "blackout_wrist"),
    "gray": ("gray_third", "gray_wrist"),
    "substitution": ("swap_third", "swap_wrist"),
}
DEFAULT_FAMILIES = ("blackout", "gray")
DIRECTION = {"wrist_dominant": "wrist", "third_dominant": "third", "either_sufficient": None}
CLASSES = ("hit", "late", "miss", "false_alarm", "correct_rejection")


def probe_curve(run_dir: Path) -> dict[str, Any]:
    """The monitored shares at each validation of a run, at the global steps a live alarm sees them.

    Args:
        run_dir: ``<study>/<run>``.

    Returns:
        ``{"steps": [...], "values": {monitor: [...]}, "offset": K, "log_first_step": s}``.

    Raises:
        ValueError: the log lacks a monitored column.
    """
    with open(run_dir / "csv" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    missing = [m for m in (*MONITORS, "val/loss") if m not in rows[0]]
    if missing:
        raise ValueError(f"{run_dir}/csv/metrics.csv: no column {missing}")
    by_step: dict[int, dict[str, str]] = {}
    for r in rows:
        cell = by_step.setdefault(int(r["step"]), {})
        cell.update({k: v for k, v in r.items() if v != ""})
    config = json.loads((run_dir / "config.json").read_text())
    m = re.search(r"step0*(\d+)\.ckpt$", str(config["train"].get("init_from") or ""))
    offset = int(m.group(1)) if m else 0
    steps, values = [], {k: [] for k in MONITORS}
    for s in sorted(by_step):
        cell = by_step[s]
        if "val/loss" not in cell:  # the at_start probe (step 0) or a training row: no validation
            continue
        steps.append(offset + s + 1)
        for k in MONITORS:
            values[k].append(float(cell[k]) if k in cell else None)
    return {"steps": steps, "values": values, "offset": offset, "log_first_step": min(by_step)}


def closed_loop(run_dir: Path, families: tuple[str, ...] = DEFAULT_FAMILIES) -> dict[int, dict[str, Any]]:
    """Success counts and regimes per evaluated checkpoint, under each removal kind of ``families``.

    Returns:
        ``{step: {"rates": {cond: [successes, completed]}, <family>: regime | None, ...}}`` (rates of clean and
        the families' view removals only; a family's regime is None where one of its conditions was not rolled out).
    """
    out = {}
    for d in sorted((run_dir / "eval").glob("step=*"), key=lambda p: int(p.name.split("=")[1])):
        records = [json.loads(line) for f in sorted(d.glob("*.jsonl")) for line in f.read_text().splitlines() if line]
        st = {c: v[POOLED] for c, v in success_stats(records).items()}
        used = ("clean", *(c for f in families for c in FAMILIES[f]))
        point: dict[str, Any] = {"rates": {c: [st[c].successes, st[c].completed] for c in used if c in st}}
        for family in families:
            third_off, wrist_off = FAMILIES[family]
            have = all(c in st and st[c].completed for c in ("clean", third_off, wrist_off))
            point[family] = (
                regime(st["clean"].rate, st[third_off].rate, st[wrist_off].rate, DEFAULT_SUFFICIENT_RATIO)
                if have
                else None
            )
        out[int(d.name.split("=")[1])] = point
    return out


def crossing(points: dict[int, dict[str, Any]]) -> dict[str, Any] | None:
    """The first evaluated checkpoint whose regime under any of its families is not ``both_needed`` (None: never)."""
    for step, p in points.items():
        for family in (f for f in p if f != "rates"):
            if p[family] not in (None, "both_needed"):
                earlier = [s for s, q in points.items() if s < step and q[family] is not None]
                return {
                    "step": step,
                    "via": family,
                    "regime": p[family],
                    "direction": DIRECTION[p[family]],
                    "window": [max(earlier, default=0), step],  # the true crossing lies in (window[0], window[1]]
                }
    return None


def classify(fired: list[dict[str, Any]], cross: dict[str, Any] | None) -> dict[str, Any]:
    """Hit / late / miss / false alarm / correct rejection of one replay against the closed-loop crossing."""
    if cross is None:
        return {"class": "false_alarm" if fired else "correct_rejection", "first": fired[0]["step"] if fired else None}
    want = cross["direction"]
    matching = [f["step"] for f in fired if want is None or f["direction"] == want]
    wrong = [f["step"] for f in fired if f["step"] not in matching]
    if not matching:
        return {"class": "miss", "first": None, "wrong_direction": wrong}
    lead = cross["step"] - matching[0]
    return {"class": "hit" if lead >= 0 else "late", "first": matching[0], "lead": lead, "wrong_direction": wrong}


def checkpoint_agreement(
    runs: dict[str, Any], curves: dict[str, dict[str, Any]], sets: dict[str, dict[str, Any]]
) -> dict[str, dict[str, int]]:
    """The band test alone (one validation's verdict, before patience) against the regime at each checkpoint.

    Over every evaluated checkpoint of the non-control runs that the run's own trainer validated (an SFT->X run's
    step-2,000 checkpoint is its parent's): positive = some regime is not ``both_needed`` there; the verdict
    agrees when it names that regime's dominant view.

    Returns:
        ``{band/require label: {"tp", "fp", "fn", "tn"}}``.
    """
    out: dict[str, dict[str, int]] = {}
    for kw in sets.values():
        label = f"{setting_label(kw)} {kw['require']}"
        if label in out:
            continue
        cm = dict(tp=0, fp=0, fn=0, tn=0)
        for run, r in runs.items():
            if run in CONTROLS:
                continue
            c = curves[run]
            once_kw = replay_kwargs({**kw, "patience": 1}, r.get("reference_bands"))
            once = replay_alarm(c["values"], c["steps"], monitors=MONITORS, **once_kw)
            verdicts = {h["step"]: h["direction"] for h in once.history}
            for step, p in r["closed_loop"].items():
                if step not in verdicts:
                    continue
                want = {DIRECTION[p[f]] for f in p if f != "rates" and p[f] not in (None, "both_needed")}
                if want:
                    agrees = verdicts[step] in want or (None in want and verdicts[step] is not None)
                    cm["tp" if agrees else "fn"] += 1
                else:
                    cm["fp" if verdicts[step] else "tn"] += 1
        out[label] = cm
    return out


def sft_band() -> tuple[float, float]:
    """``[min, max]`` of both shares over every validation of the SFT runs, rounded outward to 0.01."""
    vals = [v for r in SFT_RUNS for col in probe_curve(STUDY / r)["values"].values() for v in col if v is not None]
    return math.floor(min(vals) * 100) / 100, math.ceil(max(vals) * 100) / 100


REFERENCE_RATIO = 0.5


def settings() -> dict[str, dict[str, Any]]:
    """Every setting replayed (see the module docstring for the rule behind each).

    A ``reference`` setting has no fixed band: :func:`replay_kwargs` reads one per run off its seed's SFT run.
    """
    lo, hi = sft_band()
    return {
        "default": dict(low=0.2, high=0.8, patience=3, require="any"),
        "patience1": dict(low=0.2, high=0.8, patience=1, require="any"),
        "patience1_all": dict(low=0.2, high=0.8, patience=1, require="all"),
        "sft_band": dict(low=lo, high=hi, patience=3, require="any"),
        "sft_band_p1": dict(low=lo, high=hi, patience=1, require="any"),
        "reference": dict(reference=REFERENCE_RATIO, patience=3, require="any"),
        "reference_p1": dict(reference=REFERENCE_RATIO, patience=1, require="any"),
    }


def reference_of(study: Path, run: str) -> str:
    """The SFT run whose bands a ``reference`` setting uses for ``run``: the same seed's ``sft_s<k>`` in ``study``.

    Raises:
        ValueError: the run's name has no seed, or the study has no SFT run for it.
    """
    m = re.search(r"_s(\d+)$", run)
    ref = f"sft_s{m.group(1)}" if m else None
    if ref is None or not (study / ref / "csv" / "metrics.csv").is_file():
        raise ValueError(
            f"{study}/{run}: no same-seed SFT run ({ref or 'no _s<k> seed in the name'}) to read bands off"
        )
    return ref


def replay_kwargs(kw: dict[str, Any], bands: dict[str, tuple[float, float]] | None) -> dict[str, Any]:
    """:func:`replay_alarm`'s keyword arguments for one setting and run (``bands``: the run's reference bands)."""
    if "reference" not in kw:
        return kw
    return {"patience": kw["patience"], "require": kw["require"], "bands": bands}


def setting_label(kw: dict[str, Any]) -> str:
    """A setting's band, as the tables show it."""
    if "reference" in kw:
        return f"same seed's SFT x{kw['reference']}"
    return f"[{kw['low']}, {kw['high']}]"


def _cell(r: dict[str, Any]) -> str:
    """One table cell: the class, with the lead for hits and late hits."""
    c = r["class"]
    if c in ("hit", "late"):
        return f"{c} ({r['lead']:+d})"
    return {"false_alarm": "**false alarm**", "correct_rejection": "quiet", "miss": "**miss**"}.get(c, c)


def table(result: dict[str, Any]) -> str:
    """``table.md``: the settings, the totals, the per-checkpoint agreement and the per-run classes."""
    names = list(result["settings"])
    lines = [f"# CollapseAlarm replayed on {result['protocol']['study']}", ""]
    lines += [f"A collapse: a regime other than both_needed under {', '.join(result['protocol']['families'])}.", ""]
    lines += ["| setting | band | patience | require |", "|---|---|---|---|"]
    lines += [f"| {n} | {setting_label(s)} | {s['patience']} | {s['require']} |" for n, s in result["settings"].items()]
    n_runs = sum(1 for run in result["runs"] if run not in CONTROLS)
    lines += ["", f"Totals over the {n_runs} runs with a closed-loop regime (controls apart); leads in training steps:"]
    lines += [""]
    lines += ["| setting | hit | late | miss | false alarm | correct rejection | leads (hit +, late -) |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for n in names:
        t = result["totals"][n]
        leads = ", ".join(f"{run} {lead:+d}" for run, lead in t["leads"]) or "-"
        lines.append(f"| {n} | {' | '.join(str(t[c]) for c in CLASSES)} | {leads} |")
    n_points = sum(next(iter(result["checkpoint_agreement"].values())).values())
    lines += ["", f"The band test alone (one validation, before patience) against the regime at each of the {n_points}"]
    lines += [
        "evaluated checkpoints the runs validated themselves (positive: not both_needed under "
        f"{' or '.join(result['protocol']['families'])}):"
    ]
    lines += [""]
    lines += [
        "| band, require | agrees on collapse | flags a healthy checkpoint | misses a collapse | quiet on healthy |"
    ]
    lines += ["|---|---|---|---|---|"]
    for label, cm in result["checkpoint_agreement"].items():
        lines.append(f"| {label} | {cm['tp']} | {cm['fp']} | {cm['fn']} | {cm['tn']} |")
    lines += ["", "Per run: the closed-loop crossing (first evaluated checkpoint not both_needed; window of the true"]
    lines += ["crossing) and each setting's class (lead) with its firing steps:", ""]
    lines += ["| run | validations | crossing | " + " | ".join(names) + " |", "|---" * (3 + len(names)) + "|"]
    for run, r in result["runs"].items():
        c = r["crossing"]
        cross = "never" if c is None else f"{c['step']} {c['via']} {c['regime']} ({c['window'][0]}, {c['window'][1]}]"
        if run in CONTROLS:
            cross = f"control: {CONTROLS[run]} view only"
        cells = []
        for n in names:
            s = r["settings"][n]
            fired = ",".join(f"{f['step']}{f['direction'][0]}" for f in s["fired"]) or "-"
            cells.append(f"{_cell(s)} [{fired}]")
        steps = r["probe"]["steps"]
        lines.append(f"| {run} | {steps[0]}-{steps[-1]} ({len(steps)}) | {cross} | " + " | ".join(cells) + " |")
    lines += ["", "Firing steps: global step + w (wrist-dominant) / t (third-dominant). Controls: `fired` when the"]
    lines += ["alarm fired in the direction of the view the control uses, `missed` otherwise."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Replay every run under every setting, write ``replay.json`` and ``table.md``; returns the result."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", type=Path, default=STUDY,
                        help="the study's results folder (e.g. benchmarks/results/collapse_study_v3_mobilenet: "
                             "replayed with the settings chosen on v2, the SFT band included, i.e. out of sample)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--families", nargs="+", choices=sorted(FAMILIES), default=list(DEFAULT_FAMILIES),
                        help="the removal kinds whose regime marks a collapse (default: %(default)s); 'substitution' "
                             "adds swap_third / swap_wrist where they were rolled out")  # fmt: skip
    args = parser.parse_args(argv)
    families = tuple(dict.fromkeys(args.families))
    t0 = time.perf_counter()
    sets = settings()
    logged = sorted(p.name for p in args.study.iterdir() if (p / "csv" / "metrics.csv").is_file())
    # A run still training (no summary.json yet) has no final checkpoint to judge it by: left out, and said.
    unfinished = [r for r in logged if not (args.study / r / "summary.json").is_file()]
    runs = [r for r in logged if r not in unfinished]
    if unfinished:
        print(f"[alarm_replay] left out, still training: {', '.join(unfinished)}", flush=True)
    result: dict[str, Any] = {
        "protocol": {
            "monitors": list(MONITORS),
            "sufficient_ratio": DEFAULT_SUFFICIENT_RATIO,
            "families": list(families),
            "left_out_unfinished": unfinished,
            "study": str(args.study.relative_to(REPO)) if args.study.is_relative_to(REPO) else str(args.study),
            "sft_band_from": [str((STUDY / r).relative_to(REPO)) for r in SFT_RUNS],  # v2's, for every study
            "step_mapping": "global_step = csv step + 1 (+ K for SFT->X runs); the step-0 at_start probe is left out",
            "lead": "crossing step - first firing in the collapse's direction (upper bound: the crossing is the "
            "first evaluated checkpoint showing it)",
        },
        "settings": sets,
        "runs": {},
    }
    totals = {n: {**{c: 0 for c in CLASSES}, "leads": []} for n in sets}
    curves: dict[str, dict[str, Any]] = {}
    bands_of: dict[str, dict[str, tuple[float, float]]] = {}
    for run in runs:
        curve = curves[run] = probe_curve(args.study / run)
        points = closed_loop(args.study / run, families)
        cross = None if run in CONTROLS else crossing(points)
        shown = {k: [None if v is None else round(v, 5) for v in col] for k, col in curve["values"].items()}
        entry: dict[str, Any] = {
            "probe": {**curve, "values": shown},  # rounded for the record; the replay used the logged values
            "closed_loop": points,
            "crossing": cross,
            "settings": {},
        }
        ref = reference_of(args.study, run)  # an SFT run is its own reference (in-sample)
        entry["reference"] = ref
        if ref not in bands_of:  # one reading per SFT run, shared by every run of its seed
            ref_values = probe_curve(args.study / ref)["values"]
            bands_of[ref] = reference_bands(ref_values, monitors=MONITORS, ratio=REFERENCE_RATIO)
        entry["reference_bands"] = bands_of[ref]
        if run in CONTROLS and curve["log_first_step"] > 0:
            entry["note"] = (
                f"training log starts at step {curve['log_first_step']} (a resumed run): validations before "
                f"{curve['steps'][0]} are not in the records"
            )
        for name, kw in sets.items():
            rep = replay_alarm(curve["values"], curve["steps"], monitors=MONITORS,
                               **replay_kwargs(kw, entry.get("reference_bands")))  # fmt: skip
            fired = [{"step": f["step"], "direction": f["direction"]} for f in rep.fired]
            if run in CONTROLS:
                hit = any(f["direction"] == CONTROLS[run] for f in fired)
                verdict: dict[str, Any] = {"class": "fired" if hit else "missed"}
            else:
                verdict = classify(fired, cross)
                totals[name][verdict["class"]] += 1
                if "lead" in verdict:
                    totals[name]["leads"].append([run, verdict["lead"]])
            entry["settings"][name] = {**verdict, "fired": fired, "counts": [h["count"] for h in rep.history]}
        result["runs"][run] = entry
    result["totals"] = totals
    result["checkpoint_agreement"] = checkpoint_agreement(result["runs"], curves, sets)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "replay.json").write_text(json.dumps(result, indent=1) + "\n")
    (args.out / "table.md").write_text(table(result))
    print(table(result))
    print(f"[alarm_replay] {len(runs)} runs, {len(sets)} settings in {time.perf_counter() - t0:.1f} s -> {args.out}")
    return result


if __name__ == "__main__":
    main()
