"""The closed-loop view-collapse study on the CPU testbed (issue 12): the paper's Tables 1/3/7 and Fig. 2 at CPU scale.

Every run trains with the library's recipe (``recipes/configs/cpu_policy.yaml``: libero_spatial tasks 0-3, 24
scripted demos per task, 8 px per-view random shift, small CNN at 64 px, 5000 steps) on the same demos, then its checkpoints are rolled out on
the same held-out episodes (init states 30-39 of each task, never a demo's start; the same episode seeds for every
run and condition, so every comparison is paired):

  at 3 checkpoints (2000, 4000, 5000)  clean, blackout_third, blackout_wrist
                                       (+ the offline probe, logged during training, also at step 0)
  at the last one                      gray_third / gray_wrist (the view replaced by its mean colour: no
                                       information, none of a black frame's contrast), blur 6 / 8 of each view,
                                       the seven shift axes at the severities chosen by the SFT sweep; in a
                                       study started with it (v3), swap_third / swap_wrist too (the view
                                       replaced by another task's demo frame at the matching step, from a
                                       fixed bank of the study's demos recorded in <out>/bank.json)
  severity sweep (SFT seed 0, last)    each axis at severities 1..5 on 20 episodes (init states 30-34); per
                                       axis the severity whose SFT success is in [20 %, 80 %], nearest 50 %

Runs (seed 0 of the first three first: the most informative comparison finishes first; within a group the last
checkpoint, then the sweep and the finals, which test the claims, then the earlier checkpoints, which add curve
points):

  sft          SFT for N steps                       direct_at    Fast-AT l_inf 2/255 (both views) from scratch
  sft_swap     SFT K steps -> View Swap 25 % N-K     sft_at       SFT K -> Fast-AT 2/255
  sft_atswap   SFT K -> AT 75 % / Swap 25 %          at_third     Fast-AT 2/255 on the third view only
  at_wrist     Fast-AT 2/255 on the wrist view only  direct_at4   Fast-AT l_inf 4/255 (second budget)
  only_wrist   SFT, third view black on every step   only_third   SFT, wrist view black on every step
               (single-view controls, right after seed 0's first three: their last checkpoint under the matching
               black-out only, i.e. what one view alone can do for a policy trained to use it)
  sft_dropout  SFT K -> View Dropout 25 % N-K        sft_atdropout  SFT K -> AT 75 % / Dropout 25 % (matched ablation)
  sft_swap50   SFT K -> View Swap 50 % N-K           sft_swaplong   SFT K -> View Swap 25 % for 2 (N-K) (budget arms;
               both seeds 0 and 1: rolled out at N too, and the long one at its own last step K + 2 (N-K))

SFT->X runs start from the matching seed's SFT checkpoint at step K (weights; a fresh optimiser and schedule over
N-K steps) and are reported in global steps (K + their own); their first checkpoint *is* the SFT checkpoint, so its
episodes are copied from the SFT run, not rolled out again.

Resumable across sessions and machines from the committed records alone; checkpoints are never committed. Results
go to ``benchmarks/results/collapse_study``: the records (each run's training log ``<run>/csv/metrics.csv`` and
``summary.json``, one JSON line per episode in ``<out>/<run>/eval/step=<S>/<part>.jsonl``, the sweep's choice
``<out>/severity.json``, the demos' fingerprint ``<out>/data.json``) are committed; the checkpoints
(``<run>/checkpoints/*.ckpt``) and the stash (``<out>/stash/``) are git-ignored. A finished training run is skipped
(an interrupted one resumes from ``last.ckpt``); every evaluation skips the episodes already in its records; the
sweep's choice is frozen in ``severity.json`` once the sweep is complete. After every job, each finished run's
checkpoint that still has work (episodes to roll out, or an SFT->X run to start from it) is copied weights-only
(lzma-compressed, ~1.9 MB) to the local ``<out>/stash/<run>/step=<S>.pt.xz`` and restored from there when the
checkpoint itself is gone; a stash file is deleted once nothing needs it. A needed checkpoint that is in neither
place (a fresh clone, another machine, a job added later) is recomputed by retraining: the run is trained again
with its configuration and seed on demos with the recorded fingerprint, and must reproduce its recorded training
log value for value before its episodes continue (:func:`rebuild`); otherwise the study stops and says so. A
finished run's checkpoint wanted outside the study is recomputed the same way (each run's full configuration is in
its committed ``<run>/config.json``), or taken from the ignored checkpoint / stash folders of the machine that
trained it. A job with nothing left (a copied checkpoint, the frozen sweep) is skipped; after every job that ran,
and once at the end, the report (:func:`lightning_vrob.report.write_report`: Tables 1/3/7, McNemar against SFT,
reliance maps, curves, probe-vs-rollout Spearman) is rebuilt in ``<out>/report`` and ``<out>/summary.json`` is
rewritten atomically, with the remaining-time estimate.

    OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl .venv/bin/python benchmarks/collapse_study.py [--quick]
    .venv/bin/python benchmarks/collapse_study.py --plan      # the jobs, what is done and the projected time
    .venv/bin/python benchmarks/collapse_study.py --report    # only rebuild the report from what exists
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

import yaml  # noqa: E402

from lightning_vrob.conditions import SHIFT_AXES  # noqa: E402
from lightning_vrob.metrics import POOLED, success_stats  # noqa: E402

PRESET = REPO / "recipes" / "configs" / "cpu_policy.yaml"


# The encoder a study's policies use (issue 27 item 4). "cnn": the preset's small CNN from scratch (v2). "mobilenet":
# torchvision's ImageNet MobileNetV2 (lightning_vrob.backbones.mobilenet; its weights from `vrob-weights
# --fetch-weights`), fine-tuned at 1e-4 (a pretrained encoder at the scratch CNN's 1e-3 would mostly be retrained;
# the head keeps the preset's 1e-3), at the preset's 64 px: a training step costs 2.3x the CNN's there and 5x at
# 96 px (benchmarks/train_step.py, batch 32, 1 thread). Fixed before any of its runs.
ENCODERS: dict[str, dict[str, Any]] = {"cnn": {}, "mobilenet": {"backbone": "mobilenet", "lr_backbone": 1.0e-4}}
MIN_SFT_CLEAN = 0.85  # a new encoder's SFT seed 0 must reach this held-out clean success before its other runs


def study_preset(out: Path, encoder: str = "cnn") -> dict[str, Any]:
    """The preset as this study runs it: ``cpu_policy.yaml`` with the encoder's model settings, at the mesh detail
    the study started with.

    The render detail is part of a study's protocol (every run it compares trains and evaluates at one detail), so
    a study keeps the detail its records were made at when the preset's changes: a study recorded before the preset
    had ``data.mesh_detail`` (v2) ran at full detail and stays there; a new study takes the preset's.
    """
    cfg = yaml.safe_load(PRESET.read_text())
    cfg.setdefault("model", {}).update(ENCODERS[encoder])
    path = out / "summary.json"
    recorded = json.loads(path.read_text()).get("protocol", {}).get("preset_config") if path.is_file() else None
    if recorded is not None:
        data = cfg.setdefault("data", {})
        if "mesh_detail" in recorded.get("data", {}):
            data["mesh_detail"] = recorded["data"]["mesh_detail"]
        else:
            data.pop("mesh_detail", None)  # recorded before the option existed: full detail (its default)
    return cfg


def study_mesh_detail(out: Path) -> int | str:
    """The render detail of the study's demos and rollouts (the encoder does not change it)."""
    return study_preset(out).get("data", {}).get("mesh_detail", "full")


SUITE = "libero_spatial"
CHECKPOINT_CONDITIONS = ("clean", "blackout_third", "blackout_wrist")
FINAL_VIEW_CONDITIONS = ("gray_third", "gray_wrist", *(f"blur_{v}_{s}" for s in (6, 8) for v in ("third", "wrist")))
# The in-distribution removal (issue 27): the view replaced by the same camera's frame of another task's demo at the
# matching step. In the finals of a study that starts with it (v3); v2's finals were recorded before it existed, so
# its substitution episodes come from benchmarks/substitution_v2.py, into the same checkpoint folders.
SUBSTITUTION_CONDITIONS = ("swap_third", "swap_wrist")
BAND = (0.2, 0.8)  # the SFT success band a shift severity is chosen in (issue 12)
DEFAULT_S_PER_EPISODE = 4.5  # 2 workers, before this process has measured its own
DEFAULT_S_PER_STEP = 0.08
DEFAULT_OUT = REPO / "benchmarks" / "results" / "collapse_study"  # records committed, checkpoints git-ignored
QUICK_OUT = REPO / "runs" / "study_quick"
V3_OUT = REPO / "benchmarks" / "results" / "collapse_study_v3_mobilenet"  # --encoder mobilenet


@dataclasses.dataclass(frozen=True)
class Run:
    """One training configuration of the study."""

    name: str
    seed: int = 0
    at: tuple[tuple[str, Any], ...] = ()
    swap: tuple[tuple[str, Any], ...] = ()
    init_from_sft: bool = False  # SFT K steps (the matching seed's sft run) -> this run for N - K steps
    attacked: str = "none"  # Table 7 tag
    control: str = ""  # a single-view control: the view it never sees (rolled out only with that view blacked out)
    continuation: int = 1  # an SFT->X run trains this many times the protocol's N - K steps after SFT's K

    @property
    def key(self) -> str:
        return f"{self.name}_s{self.seed}"

    @property
    def parent(self) -> Run | None:
        return Run("sft", self.seed) if self.init_from_sft else None


def last_step(run_: Run, p: Protocol) -> int:
    """Global step of ``run_``'s last checkpoint: N, or K + c (N - K) for a continuation ``c`` times as long."""
    return p.steps if run_.parent is None else p.sft_steps + run_.continuation * (p.steps - p.sft_steps)


def eval_steps_of(run_: Run, p: Protocol) -> tuple[int, ...]:
    """The checkpoints ``run_`` is rolled out at: the protocol's, and a longer run's own last one."""
    return tuple(sorted({*p.eval_steps, last_step(run_, p)}))


AT2 = (("enabled", True), ("eps", 2 / 255), ("norm", "linf"), ("ramp_steps", 250))
SWAP = (("enabled", True), ("prob", 0.25))


def _with(base: tuple[tuple[str, Any], ...], **kw: Any) -> tuple[tuple[str, Any], ...]:
    return tuple({**dict(base), **kw}.items())


def first_runs(seed: int) -> list[Run]:
    return [
        Run("sft", seed),
        Run("direct_at", seed, at=_with(AT2, views="both"), attacked="both"),
        Run("sft_swap", seed, swap=SWAP, init_from_sft=True),
    ]


def _at_mixed(name: str, view_aug: tuple[tuple[str, Any], ...]) -> Run:
    """SFT K -> AT on 75 % of steps, ``view_aug`` (Swap or Dropout) on the other 25 % (seed 0, as the paper's)."""
    return Run(
        name,
        0,
        at=_with(AT2, prob=0.75),
        swap=_with(view_aug, exclusive_with_at=True),
        init_from_sft=True,
        attacked="both",
    )


def other_runs() -> list[Run]:
    return [
        Run("sft_at", 0, at=AT2, init_from_sft=True, attacked="both"),
        _at_mixed("sft_atswap", SWAP),
        Run("at_third", 0, at=_with(AT2, views="third"), attacked="third"),
        Run("at_wrist", 0, at=_with(AT2, views="wrist"), attacked="wrist"),
        Run("direct_at4", 0, at=_with(AT2, eps=4 / 255), attacked="both"),
    ]


# Single-view controls: SFT with one view blacked out on every training step (View Dropout of that view with
# probability 1), i.e. a policy trained for the other view alone. Rolled out under the matching black-out (its own
# input; the other conditions would only show it off its training distribution) they tell
# what one view can do on this testbed when a policy is *trained* to use it alone: the ceiling of any method's
# success under that black-out, and so whether the `either_sufficient` regime the paper reports for SFT->Swap is
# reachable here at all.
def _blacked(view: str) -> tuple[tuple[str, Any], ...]:
    return (("enabled", True), ("prob", 1.0), ("mode", "dropout"), ("views", view), ("sample_prob", 1.0))


def control_runs() -> list[Run]:
    return [
        Run("only_wrist", 0, swap=_blacked("third"), control="third", attacked="none; third view black in training"),
        Run("only_third", 0, swap=_blacked("wrist"), control="wrist", attacked="none; wrist view black in training"),
    ]


# The paper's matched View Dropout ablation (App., "View Swap versus matched View Dropout"; issue 27): the same
# continuations as SFT->Swap and SFT->AT+Swap with the chosen view blacked out instead of swapped (mode "dropout",
# the same 25 % of steps, the same view draw). Seeds 0 and 1 of SFT->Dropout (the first two, fixed before any of
# them ran: the claim needs >= 2 seeds against each seed's own SFT), seed 0 of SFT->AT+Dropout (as SFT->AT+Swap).
DROPOUT = _with(SWAP, mode="dropout")
MATCHED_SWAP = {"sft_dropout": "sft_swap", "sft_atdropout": "sft_atswap"}  # the Swap run each Dropout run matches


def dropout_runs() -> list[Run]:
    return [
        Run("sft_dropout", 0, swap=DROPOUT, init_from_sft=True),
        Run("sft_dropout", 1, swap=DROPOUT, init_from_sft=True),
        _at_mixed("sft_atdropout", DROPOUT),
    ]


# Swap's budget (issue 27): is SFT->Swap's missing either-view fallback a matter of too few swapped steps? The same
# continuation from the same seed's SFT at K with Swap on 50 % of steps (twice the swapped steps), and with Swap at
# 25 % for a continuation twice as long (K + 2 (N - K): 8,000 global steps for v2; rolled out at the protocol's
# checkpoints, N included, and at its own last one). Seeds 0 and 1 of each, fixed before any of them ran.
MATCHED_BUDGET = {"sft_swap50": "sft_swap", "sft_swaplong": "sft_swap"}  # the Swap run each budget arm extends


def budget_runs() -> list[Run]:
    return [
        *(Run("sft_swap50", s, swap=_with(SWAP, prob=0.5), init_from_sft=True) for s in (0, 1)),
        *(Run("sft_swaplong", s, swap=SWAP, init_from_sft=True, continuation=2) for s in (0, 1)),
    ]


def all_runs(seeds: int) -> list[Run]:
    firsts = [r for s in range(1, seeds) for r in first_runs(s)]
    return first_runs(0) + control_runs() + firsts + other_runs() + dropout_runs() + budget_runs()


def study_runs(p: Protocol) -> list[Run]:
    """The runs of a study: v2's (the CNN) all of them; another encoder's its SFT, Direct AT and SFT->Swap per seed."""
    return all_runs(p.seeds) if p.encoder == "cnn" else [r for s in range(p.seeds) for r in first_runs(s)]


def encoder_gate(p: Protocol) -> str | None:
    """Why a study on a new encoder stops before its other runs (None: go on, or not measured yet).

    Issue 27: the encoder's SFT seed 0 must first reach MIN_SFT_CLEAN held-out clean success at N; below it, its
    Direct AT and Swap runs would be read against a policy that does not solve the testbed."""
    if p.encoder == "cnn":
        return None
    rows = [r for r in records(eval_file(p, Run("sft", 0), p.steps, "views")) if r["condition"] == "clean"]
    n = len(p.tasks) * len(p.init_states)
    if len(rows) < n:
        return None
    k = sum(bool(r["success"]) for r in rows)
    if k / n >= p.min_sft_clean:
        return None
    return (f"--encoder {p.encoder}: SFT seed 0 reached {k}/{n} held-out clean success at step {p.steps}, below the "
            f"{p.min_sft_clean:.0%} its other runs need; the study stops here (its records stay)")  # fmt: skip


# ------------------------------------------------------------------------------------------------ protocol
@dataclasses.dataclass
class Protocol:
    """What every run shares: steps, checkpoints, episodes, severities."""

    out: Path
    steps: int = 5000
    sft_steps: int = 2000
    ckpt_every: int = 1000
    eval_steps: tuple[int, ...] = (2000, 4000, 5000)
    tasks: tuple[int, ...] = (0, 1, 2, 3)
    init_states: tuple[int, ...] = tuple(range(30, 40))
    sweep_init_states: tuple[int, ...] = tuple(range(30, 35))
    seen_init_states: tuple[int, ...] = tuple(range(1, 11))  # demo starts of every task (training episodes)
    severities: tuple[int, ...] = (1, 2, 3, 4, 5)
    workers: int = 2
    max_steps: int | None = None  # rollout step limit (None: the suite's, 220 for libero_spatial)
    seeds: int = 3
    severity_override: dict[str, int] | None = None
    episodes_per_task: int | None = None  # demos per task (None: the preset's)
    generate_workers: int | None = None  # demo generation processes (None: the preset's; 1: in this process)
    encoder: str = "cnn"  # see ENCODERS
    min_sft_clean: float = MIN_SFT_CLEAN  # a new encoder's gate (--quick: 0, toy sizes solve nothing)
    substitution: bool = False  # the finals add SUBSTITUTION_CONDITIONS (a new study: v3)

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"--encoder: expected one of {sorted(ENCODERS)}, got {self.encoder!r}")
        if not 0 < self.sft_steps < self.steps:
            raise ValueError(f"--sft-steps: expected 0 < K < --steps={self.steps}, got {self.sft_steps}")
        bad = [s for s in self.eval_steps if s % self.ckpt_every or not self.sft_steps <= s <= self.steps]
        if bad or self.sft_steps % self.ckpt_every:
            raise ValueError(
                f"--eval-steps {list(self.eval_steps)} / --sft-steps {self.sft_steps}: every checkpoint step must be a "
                f"multiple of --ckpt-every={self.ckpt_every} in [K, N]"
            )
        if self.steps not in self.eval_steps:
            raise ValueError(f"--eval-steps: must include the last step {self.steps}")
        if self.substitution and len(self.tasks) < 2:
            raise ValueError(
                f"--tasks {list(self.tasks)}: the substitution condition shows another task's demo frame, so it "
                "needs at least two tasks"
            )

    @property
    def final_parts(self) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """``(records file stem, conditions)`` of a run's final evaluation, in the order they are rolled out: v2's
        one ``final`` part; with the substitution condition, the view removals (``removals``: gray and substituted
        views) first, then ``final`` (blur and the shift axes)."""
        if not self.substitution:
            return (("final", (*FINAL_VIEW_CONDITIONS, *SHIFT_AXES)),)
        removals = (*FINAL_VIEW_CONDITIONS[:2], *SUBSTITUTION_CONDITIONS)
        return ("removals", removals), ("final", (*FINAL_VIEW_CONDITIONS[2:], *SHIFT_AXES))

    @property
    def final_conditions(self) -> tuple[str, ...]:
        """The conditions of a run's final evaluation (beside the checkpoints' clean and black-outs)."""
        return tuple(c for _, conds in self.final_parts for c in conds)

    def describe(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["preset"] = str(PRESET.relative_to(REPO))
        d["preset_config"] = study_preset(self.out, self.encoder)  # results are tied to this exact configuration
        d["suite"] = SUITE
        d["episodes_per_condition"] = len(self.tasks) * len(self.init_states)
        d["checkpoint_conditions"] = list(CHECKPOINT_CONDITIONS)
        d["final_conditions"] = list(self.final_conditions)
        return d


def recipe_configs(run_: Run, p: Protocol, output_dir: Path | None = None) -> dict[str, Any]:
    """The recipe's configuration groups for one run (the preset with the run's AT / Swap and the study's steps).

    ``output_dir``: where the run folder goes (default ``p.out``; a rebuild trains in a scratch folder)."""
    from lightning_vrob.recipe import RecipeConfig

    cfg = study_preset(p.out, p.encoder)
    g = {k: dict(cfg.get(k, {})) for k in ("data", "model", "train", "probe", "rollout")}
    g["train"].update(
        max_steps=last_step(run_, p), val_every_n_steps=p.ckpt_every, checkpoint_every_n_steps=p.ckpt_every, seed=run_.seed,
        output_dir=str(output_dir or p.out), run_name=run_.key, ckpt_path="last",
    )  # fmt: skip
    g["data"]["tasks"] = list(p.tasks)  # the study's tasks are trained and evaluated
    g["data"]["seed"] = 0  # the same demos, split and data order for every run: seeds vary the initialisation
    if p.episodes_per_task is not None:
        g["data"]["episodes_per_task"] = p.episodes_per_task
    if p.generate_workers is not None:
        g["data"]["generate_workers"] = p.generate_workers
    g["rollout"]["enabled"] = False  # rolled out per checkpoint below, resumably
    g["probe"].update(enabled=True, at_start=True)
    g["at"], g["swap"] = dict(run_.at), dict(run_.swap)
    if run_.parent is not None:
        g["train"].update(
            init_from=str(checkpoint(run_.parent, p, p.sft_steps)), max_steps=last_step(run_, p) - p.sft_steps
        )
    group_classes = typing.get_type_hints(RecipeConfig)  # data -> DataConfig, ... (the recipe's own groups)
    return {k: cls(**g.get(k, {})) for k, cls in group_classes.items()}


def offset(run_: Run, p: Protocol) -> int:
    """Global step of the run's own step 0."""
    return p.sft_steps if run_.parent is not None else 0


def checkpoint(run_: Run, p: Protocol, global_step: int) -> Path:
    if run_.parent is not None and global_step == p.sft_steps:
        return checkpoint(run_.parent, p, global_step)
    return p.out / run_.key / "checkpoints" / f"step{global_step - offset(run_, p):06d}.ckpt"


def trained(run_: Run, p: Protocol) -> bool:
    return (p.out / run_.key / "summary.json").is_file()


def checkpoint_owner(run_: Run, p: Protocol, global_step: int) -> Run:
    """The run that trained ``run_``'s checkpoint at ``global_step`` (an SFT->X run's first one is its parent's)."""
    return run_.parent if run_.parent is not None and global_step == p.sft_steps else run_


# ------------------------------------------------------------------------------------------------ data
# "The same demos for every run" is checked, not assumed: demos are generated on each machine (they are ~650 MB, not
# committed) and a generation on other code or another machine need not be bit-identical. The first training of a
# study records a SHA-256 of every array of the demos it reads (per task file) in <out>/data.json; every later
# training (new runs, rebuilds, other sessions) must read demos with the same fingerprint, or the study stops.
_DATA_CHECKED: dict[Path, dict[str, str]] = {}


def demo_paths(p: Protocol) -> list[Path]:
    """The demo files every run trains on (generated first when the cache lacks them; data seed 0 for all runs)."""
    from lightning_vrob.recipe.build import make_data, plan_data

    cfg = recipe_configs(Run("sft", 0), p)
    paths, _ = make_data(plan_data(cfg["data"], cfg["rollout"], cfg["train"].seed), cfg["data"], cfg["train"].seed)
    return paths


def fingerprint(paths: Sequence[Path], episodes: int | None) -> dict[str, str]:
    """``file name -> SHA-256`` over every dataset (name and bytes) of the first ``episodes`` demos of each file."""
    import hashlib

    import h5py

    out = {}
    for path in paths:
        h = hashlib.sha256()
        with h5py.File(path, "r") as f:
            demos = sorted(f["data"], key=lambda k: int(k.rsplit("_", 1)[-1]))[:episodes]
            for demo in demos:
                names: list[str] = []

                def collect(name: str, obj: Any, names: list[str] = names) -> None:
                    if isinstance(obj, h5py.Dataset):
                        names.append(name)

                f["data"][demo].visititems(collect)
                for name in sorted(names):
                    h.update(f"{demo}/{name}".encode())
                    h.update(f["data"][demo][name][()].tobytes())
        out[Path(path).name] = h.hexdigest()
    return out


def check_data(p: Protocol) -> dict[str, str]:
    """Fingerprint the demos; record it on the study's first training, refuse a training on other demos."""
    if p.out in _DATA_CHECKED:
        return _DATA_CHECKED[p.out]
    episodes = p.episodes_per_task or study_preset(p.out, p.encoder)["data"].get("episodes_per_task")
    got = fingerprint(demo_paths(p), episodes)
    path = p.out / "data.json"
    if path.is_file():
        recorded = json.loads(path.read_text())["sha256"]
        differ = sorted(k for k in set(recorded) | set(got) if recorded.get(k) != got.get(k))
        if differ:
            raise SystemExit(
                f"{path}: the demos here are not the ones this study's runs trained on (differ: {', '.join(differ)}); "
                "a new training would not see the same data. Restore that demo cache, or start a new --out"
            )
    else:
        _write_json(path, {"episodes_per_task": episodes, "sha256": got})
    _DATA_CHECKED[p.out] = got
    return got


_BANKS: dict[Path, Any] = {}


def substitution_bank(p: Protocol) -> Any:
    """The fixed bank the ``swap_<view>`` episodes of every run and checkpoint draw from (paired across runs): two
    demos per task of the study's own training demos (its detail, its frames), drawn with seed 0. Recorded in
    ``<out>/bank.json`` on first use; a resumed study refuses another bank."""
    if p.out in _BANKS:
        return _BANKS[p.out]
    from lightning_vrob.data import MultiViewChunkDataset
    from lightning_vrob.sim.rollout import SubstitutionBank

    check_data(p)  # the bank's demos are the ones the runs trained on (the first `episodes` of each file)
    episodes = p.episodes_per_task or study_preset(p.out, p.encoder)["data"].get("episodes_per_task")
    data = MultiViewChunkDataset(demo_paths(p), max_episodes_per_file=episodes)
    bank = SubstitutionBank.from_dataset(data, per_task=2, seed=0)
    path = p.out / "bank.json"
    if path.is_file() and json.loads(path.read_text())["fingerprint"] != bank.fingerprint:
        raise SystemExit(
            f"{path}: this study's substitution episodes drew from bank {json.loads(path.read_text())['fingerprint']}, "
            f"these demos give {bank.fingerprint}; restore the study's demo cache or start a new --out"
        )
    if not path.is_file():
        _write_json(path, bank.describe())
    _BANKS[p.out] = bank
    return bank


# ------------------------------------------------------------------------------------------------ rebuilds
# The study's durable state is its records (committed: run logs, per-episode JSON lines, the sweep's choice); its
# checkpoints are not (git ignores *.ckpt: a few MB each, dozens of them). On a fresh clone a checkpoint that still
# has episodes to roll out is rebuilt: the run is trained again (same configuration, seed and demos) in a scratch
# folder, and its training log must reproduce the recorded one step for step before the new checkpoints are taken
# in place of the lost ones. Otherwise the run's recorded episodes would belong to another policy than the new ones.
REBUILD_DIR = "_rebuild"
REPRO_COLUMNS = ("train/loss", "val/loss", "lr/backbone", "lr/head")  # deterministic columns (not the timings)
REPRO_RTOL = 1e-12  # relative: the same code on the same kind of machine reproduces its log exactly (CSV holds repr)


def verify_reproduced(recorded: Path, rebuilt: Path, key: str) -> int:
    """Check that a rebuilt run's training log equals the recorded one; returns the number of values compared.

    Raises:
        RuntimeError: a deterministic column differs (which, where, both values) or the recorded log is missing.
    """
    import numpy as np
    import pandas as pd

    if not recorded.is_file():
        raise RuntimeError(f"{key}: no recorded training log ({recorded}) to check a rebuilt checkpoint against")
    a, b = pd.read_csv(recorded), pd.read_csv(rebuilt)
    compared = 0
    for col in (c for c in REPRO_COLUMNS if c in a.columns):
        x = a[["step", col]].dropna()
        y = b[["step", col]].dropna() if col in b.columns else b.iloc[:0][["step"]].assign(**{col: []})
        if len(x) != len(y) or not np.array_equal(x["step"].to_numpy(), y["step"].to_numpy()):
            raise RuntimeError(
                f"{key}: the rebuilt training log has {col} at {len(y)} steps, the recorded one at {len(x)}: "
                "not the same run"
            )
        rec, new = x[col].to_numpy(float), y[col].to_numpy(float)
        bad = np.flatnonzero(~np.isclose(new, rec, rtol=REPRO_RTOL, atol=0.0))
        if bad.size:
            i = int(bad[0])
            raise RuntimeError(
                f"{key}: the rebuilt training does not reproduce the recorded one ({col} at step "
                f"{int(x['step'].iloc[i])}: recorded {float(rec[i])!r}, rebuilt {float(new[i])!r}; {bad.size} of {len(rec)} values "
                f"differ). Its recorded episodes belong to another policy: move {recorded.parents[1] / 'eval'} aside "
                "to evaluate the rebuilt run from scratch, or restore the original checkpoints"
            )
        compared += len(rec)
    return compared


def rebuild(run_: Run, p: Protocol, clock: Clock) -> None:
    """Train ``run_`` again in ``<out>/_rebuild``, check it reproduces its recorded log, and put its checkpoints in place."""
    from lightning_vrob.recipe import run

    if run_.parent is not None:
        ensure_checkpoint(run_.parent, p, p.sft_steps, clock)
    scratch = p.out / REBUILD_DIR
    new_dir = scratch / run_.key
    if new_dir.exists():  # an interrupted rebuild: start over (its log must be one uninterrupted run)
        shutil.rmtree(new_dir)
    check_data(p)
    cfg = recipe_configs(run_, p, output_dir=scratch)
    t0 = time.perf_counter()
    print(
        f"[rebuild] {run_.key}: its checkpoints are missing; training {cfg['train'].max_steps} steps again", flush=True
    )
    run(**cfg)
    dt = time.perf_counter() - t0
    clock.train_s += dt
    clock.train_steps += cfg["train"].max_steps
    n = verify_reproduced(p.out / run_.key / "csv" / "metrics.csv", new_dir / "csv" / "metrics.csv", run_.key)
    dst = p.out / run_.key / "checkpoints"
    dst.mkdir(parents=True, exist_ok=True)
    for f in sorted((new_dir / "checkpoints").glob("step*.ckpt")):
        os.replace(f, dst / f.name)
    shutil.rmtree(new_dir)
    print(f"[rebuild] {run_.key}: {dt:.0f} s; its log reproduces the recorded one ({n} values equal)", flush=True)


# The stash: a weights-only copy (no optimiser state; lzma-compressed, 1.9 MB for the preset's CNN policy) of every
# finished run's checkpoint that still has work (episodes to roll out, or an SFT->X run to start from it), kept in
# the git-ignored <out>/stash: model weights are never committed (tests/test_repo_hygiene.py). It lets a restarted
# study on the same machine continue on the very same policies when a checkpoint folder was cleaned; a fresh machine
# has neither and rebuilds (above). Lossless: the restored checkpoint holds the same tensors bit for bit. A
# checkpoint leaves the stash once nothing needs it.
STASH_DIR = "stash"
TRAINING_STATE = ("optimizer_states", "lr_schedulers", "loops", "callbacks")  # not needed to evaluate or start from


def stash_file(p: Protocol, owner: Run, global_step: int) -> Path:
    return p.out / STASH_DIR / owner.key / f"step={global_step}.pt.xz"


def write_stash(ckpt: Path, dst: Path) -> None:
    """``dst``: ``ckpt`` without its training state, as ``torch.save`` bytes compressed with lzma (atomic)."""
    import io
    import lzma

    import torch

    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    buf = io.BytesIO()
    torch.save({k: v for k, v in state.items() if k not in TRAINING_STATE}, buf)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.write_bytes(lzma.compress(buf.getvalue(), preset=9))
    os.replace(tmp, dst)


def restore_stash(stashed: Path, ckpt: Path) -> None:
    """Write the checkpoint a stash file holds to ``ckpt`` (atomic)."""
    import lzma

    ckpt.parent.mkdir(parents=True, exist_ok=True)
    tmp = ckpt.with_name(ckpt.name + ".tmp")
    tmp.write_bytes(lzma.decompress(stashed.read_bytes()))
    os.replace(tmp, ckpt)


def pending_checkpoints(jobs: Sequence[Job], p: Protocol) -> dict[tuple[str, int], Run]:
    """``(owner key, global step) -> owner`` of the finished runs' checkpoints that the remaining ``jobs`` need."""
    need: dict[tuple[str, int], Run] = {}
    for j in jobs:
        s, e = remaining(j, p)
        if e and j.kind in ("eval", "seen", "sweep", "final"):
            owner, step = checkpoint_owner(j.run, p, j.step), j.step
        elif s and j.run.parent is not None:
            owner, step = j.run.parent, p.sft_steps
        else:
            continue
        if trained(owner, p):
            need[(owner.key, step)] = owner
    return need


def sync_stash(jobs: Sequence[Job], p: Protocol, all_jobs: Sequence[Job] | None = None) -> list[Path]:
    """Stash every pending checkpoint that exists here and drop the stashed ones nothing needs; returns the stash.

    ``all_jobs``: the whole study's plan when ``jobs`` is a part of it (``--only``): a stash file the rest of the
    study still needs is kept, not deleted because this part does not need it."""
    need = pending_checkpoints(jobs, p)
    for (_, step), owner in need.items():
        src, dst = checkpoint(owner, p, step), stash_file(p, owner, step)
        if src.is_file() and not dst.is_file():
            write_stash(src, dst)
    kept = need if all_jobs is None else {**pending_checkpoints(all_jobs, p), **need}
    keep = {stash_file(p, owner, step) for (_, step), owner in kept.items()}
    for f in sorted((p.out / STASH_DIR).glob("*/step=*")):  # what nothing needs (or an older format)
        if f not in keep:
            f.unlink()
    return sorted(f for f in keep if f.is_file())


def ensure_checkpoint(run_: Run, p: Protocol, global_step: int, clock: Clock) -> Path:
    """The checkpoint of ``run_`` at ``global_step``: restored from the stash, or (a finished run whose checkpoints
    are missing) rebuilt."""
    ckpt = checkpoint(run_, p, global_step)
    if ckpt.is_file():
        return ckpt
    owner = checkpoint_owner(run_, p, global_step)
    stashed = stash_file(p, owner, global_step)
    if stashed.is_file():
        restore_stash(stashed, ckpt)
        print(f"[stash] {owner.key} @{global_step}: checkpoint restored from {stashed}", flush=True)
        return ckpt
    if not trained(owner, p):
        raise FileNotFoundError(f"{run_.key}: no checkpoint for global step {global_step} ({ckpt})")
    rebuild(owner, p, clock)
    if not ckpt.is_file():
        raise FileNotFoundError(
            f"{run_.key}: the rebuilt run wrote no checkpoint for global step {global_step} ({ckpt})"
        )
    return ckpt


# ------------------------------------------------------------------------------------------------ jobs
@dataclasses.dataclass
class Job:
    """One resumable unit of work: train a run, or roll out one checkpoint under some conditions."""

    kind: str  # train | eval | copy | seen | sweep | final
    run: Run
    step: int = 0
    part: str = ""
    conditions: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return f"{self.kind} {self.run.key}" + (f" @{self.step} {self.part}" if self.kind != "train" else "")


def eval_file(p: Protocol, run_: Run, step: int, part: str) -> Path:
    return p.out / run_.key / "eval" / f"step={step}" / f"{part}.jsonl"


def seen_file(p: Protocol, run_: Run, step: int) -> Path:
    """Clean rollouts from *training* init states (kept outside the run folder: not in its held-out tables)."""
    return p.out / "seen" / run_.key / f"step={step}.jsonl"


def sweep_file(p: Protocol) -> Path:
    """The sweep's episodes (every axis and severity in one file: the records carry their severity)."""
    return p.out / "sweep" / Run("sft", 0).key / f"step={p.steps}.jsonl"


def plan(p: Protocol, runs: Sequence[Run]) -> list[Job]:
    """Every job, in the order that finishes the most informative comparisons first."""
    keys = {r.key for r in runs}
    # seed 0's main comparison and the single-view controls (their views tell whether either view alone can
    # suffice here: read before the finals)
    groups = [[r for r in first_runs(0) + control_runs() if r.key in keys]]
    groups += [[r for r in first_runs(s) if r.key in keys] for s in range(1, p.seeds)]
    # the other runs as one group: every one's black-outs (collapse or not; Table 7's placement pair) before any of
    # their finals, which take ~4x as many episodes
    groups.append([r for r in other_runs() if r.key in keys])
    groups.append([r for r in dropout_runs() if r.key in keys])  # added after v2's 16 runs had finished
    groups.append([r for r in budget_runs() if r.key in keys])  # added after the Dropout runs
    jobs: list[Job] = []
    for group in groups:
        for r in group:
            if r.parent is not None and r.parent.key not in {j.run.key for j in jobs if j.kind == "train"}:
                jobs.append(Job("train", r.parent))
            conditions = (f"blackout_{r.control}",) if r.control else CHECKPOINT_CONDITIONS
            jobs += [Job("train", r), Job("eval", r, last_step(r, p), "views", conditions)]
            if r.name == "sft":  # training-init success: cheap (the policy mostly succeeds there), so early
                jobs.append(Job("seen", r, p.steps, "seen", ("clean",)))
        group = [r for r in group if not r.control]  # a control: its last checkpoint, its own input only
        # the finals (gray/blur/shift axes) test the paper's claims; earlier checkpoints only add curve points. A
        # study with the substitution condition rolls every run's removals out before any run's blur and shift
        # axes: they decide the regime question (does SFT->Swap survive either view's removal?)
        for part, conds in p.final_parts:
            for r in group:
                if not any(j.kind == "sweep" for j in jobs):  # the final shift axes need the SFT sweep's severities
                    jobs += [Job("train", Run("sft", 0)), Job("sweep", Run("sft", 0), p.steps, "sweep", SHIFT_AXES)]
                jobs.append(Job("final", r, last_step(r, p), part, conds))
        for r in group:
            for s in eval_steps_of(r, p)[:-1]:
                shared = r.parent is not None and s == p.sft_steps
                jobs.append(Job("copy" if shared else "eval", r, s, "views", CHECKPOINT_CONDITIONS))
    seen: set[tuple[str, str, int, str]] = set()
    unique = []
    for j in jobs:
        k = (j.kind, j.run.key, j.step, j.part)
        if k not in seen:
            seen.add(k)
            unique.append(j)
    return unique


def episode_specs(p: Protocol, conditions: Sequence[str], init_states: Sequence[int], severity: dict[str, int] | None):
    from lightning_vrob.callbacks.closed_loop_eval import build_episode_plan

    specs = []
    for cond in conditions:
        sev = (severity or {}).get(cond)
        specs += build_episode_plan([SUITE], list(p.tasks), list(init_states), [cond], seed=0, severity=sev)
    return specs


def done_keys(path: Path) -> set[str]:
    from lightning_vrob._jsonio import read_jsonl
    from lightning_vrob.sim.rollout import EpisodeSpec

    keys: set[str] = set()
    for r in read_jsonl(path).rows:  # a torn last line of an interrupted run is skipped
        try:
            spec = EpisodeSpec(r["suite"], r["task_id"], r["init_state"], r["condition"], r["seed"], r["severity"])
        except (KeyError, TypeError, ValueError):
            continue
        if not r.get("error"):  # an episode without an outcome (crash, timeout) is run again
            keys.add(spec.key)
    return keys


def records(path: Path) -> list[dict[str, Any]]:
    from lightning_vrob.report.loading import read_rollouts_jsonl

    return read_rollouts_jsonl(path)[0] if path.is_file() else []


# ------------------------------------------------------------------------------------------------ severities
def sweep_rates(p: Protocol) -> dict[str, dict[int, dict[str, float]]]:
    """``axis -> severity -> {k, n, rate, lo, hi}`` of what the sweep has measured."""
    out: dict[str, dict[int, dict[str, float]]] = {}
    recs = records(sweep_file(p))
    for axis in SHIFT_AXES:
        for sev in p.severities:
            mine = [r for r in recs if r.get("condition") == axis and r.get("severity") == sev]
            if mine:
                st = success_stats(mine)[axis][POOLED]
                out.setdefault(axis, {})[sev] = {
                    "k": st.successes, "n": st.completed, "rate": st.rate, "lo": st.interval[0], "hi": st.interval[1],
                }  # fmt: skip
    return out


def sweep_todo(p: Protocol, axis: str) -> list[int]:
    """Severities still to run for ``axis``: in increasing order, stopping above one where SFT is at 0 (floor)."""
    rates = sweep_rates(p).get(axis, {})
    todo = []
    n_want = len(p.tasks) * len(p.sweep_init_states)
    for sev in p.severities:
        got = rates.get(sev)
        if got and got["n"] >= n_want:
            if got["k"] == 0:  # the floor: harder severities cannot be in the band (assumes monotone difficulty)
                break
            continue
        todo.append(sev)
        break  # the next severity depends on this one's result
    return todo


def choose_severity(rates: dict[int, dict[str, float]]) -> tuple[int | None, str]:
    """The severity whose rate is in :data:`BAND`, nearest 50 % (ties: the milder); else the nearest to the band."""
    if not rates:
        return None, "not measured"
    lo, hi = BAND
    inside = [s for s, r in rates.items() if lo <= r["rate"] <= hi]
    if inside:
        return min(inside, key=lambda s: (abs(rates[s]["rate"] - 0.5), s)), "in band"
    dist = lambda s: max(lo - rates[s]["rate"], rates[s]["rate"] - hi)  # noqa: E731
    best = min(rates, key=lambda s: (dist(s), s))
    return best, f"no severity in band: nearest {rates[best]['rate']:.2f}"


def severities(p: Protocol) -> dict[str, int]:
    """The frozen per-axis severities (``severity.json``), or the override; raises if the sweep is unfinished."""
    if p.severity_override:
        return dict(p.severity_override)
    path = p.out / "severity.json"
    if path.is_file():
        return {k: int(v["severity"]) for k, v in json.loads(path.read_text()).items()}
    raise RuntimeError("the severity sweep has not finished; run the sweep job first (or pass --severity)")


def freeze_severities(p: Protocol) -> dict[str, Any]:
    rates = sweep_rates(p)
    choice = {}
    for axis in SHIFT_AXES:
        sev, why = choose_severity(rates.get(axis, {}))
        if sev is None:
            raise RuntimeError(f"sweep: no measurement for axis {axis!r}")
        choice[axis] = {"severity": sev, "why": why, "rate": rates[axis][sev]["rate"]}
    _write_json(p.out / "severity.json", choice)
    return choice


# ------------------------------------------------------------------------------------------------ execution
def recorded_progress(path: Path) -> dict[str, Any]:
    """The ``progress`` an earlier process wrote into ``summary.json`` ({} when there is none or it is unreadable)."""
    try:
        progress = json.loads(path.read_text()).get("progress", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return progress if isinstance(progress, dict) else {}


class Clock:
    """Measured costs of this process (seconds per training step and per episode), for the estimate."""

    FIELDS = ("train_s", "train_steps", "eval_s", "episodes")

    def __init__(self, measured: dict[str, float] | None = None) -> None:
        """``measured``: the counters an earlier process wrote (``summary.json`` progress/clock), so a resumed
        study projects its remaining time from this machine's rates from the first line on."""
        for k in self.FIELDS:
            setattr(self, k, float((measured or {}).get(k, 0.0)))

    def state(self) -> dict[str, float]:
        return {k: round(getattr(self, k), 3) for k in self.FIELDS}

    @classmethod
    def from_summary(cls, path: Path) -> Clock:
        return cls(recorded_progress(path).get("clock"))

    @property
    def s_per_step(self) -> float:
        return self.train_s / self.train_steps if self.train_steps else DEFAULT_S_PER_STEP

    @property
    def s_per_episode(self) -> float:
        return self.eval_s / self.episodes if self.episodes >= 5 else DEFAULT_S_PER_EPISODE


def rollout(p: Protocol, run_: Run, step: int, specs: list[Any], path: Path, clock: Clock, label: str) -> None:
    from lightning_vrob.module import MultiViewVLAModule
    from lightning_vrob.sim.rollout import run_episodes

    todo = [s for s in specs if s.key not in done_keys(path)]
    if not todo:
        return
    ckpt = ensure_checkpoint(run_, p, step, clock)
    policy = MultiViewVLAModule.load_from_checkpoint(str(ckpt), map_location="cpu", weights_only=True).eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_json(path.parent / "summary.json", {"step": step})  # the checkpoint's global step, for the report
    t0 = time.perf_counter()
    run_episodes(
        policy,
        specs,
        num_workers=p.workers,
        results_path=path,
        image_size=128,
        max_steps=p.max_steps,
        retry_errors=True,
        mesh_detail=study_mesh_detail(p.out),
        substitution_bank=substitution_bank(p) if any(s.condition in SUBSTITUTION_CONDITIONS for s in specs) else None,
    )
    dt = time.perf_counter() - t0
    clock.eval_s += dt
    clock.episodes += len(todo)
    print(f"[{label}] {len(todo)} episodes in {dt:.0f} s", flush=True)


def execute(job: Job, p: Protocol, clock: Clock) -> None:
    if job.kind == "train":
        if trained(job.run, p):
            return
        from lightning_vrob.recipe import run

        if job.run.parent is not None:  # its start: the parent's checkpoint at K (rebuilt if lost)
            ensure_checkpoint(job.run.parent, p, p.sft_steps, clock)
        check_data(p)
        cfg = recipe_configs(job.run, p)
        t0 = time.perf_counter()
        print(f"[train] {job.run.key}: {cfg['train'].max_steps} steps", flush=True)
        run(**cfg)
        dt = time.perf_counter() - t0
        clock.train_s += dt
        clock.train_steps += cfg["train"].max_steps
        print(f"[train] {job.run.key}: {dt:.0f} s", flush=True)
    elif job.kind == "eval":
        specs = episode_specs(p, job.conditions, p.init_states, None)
        rollout(p, job.run, job.step, specs, eval_file(p, job.run, job.step, job.part), clock, job.label)
    elif job.kind == "seen":
        specs = episode_specs(p, job.conditions, p.seen_init_states, None)
        rollout(p, job.run, job.step, specs, seen_file(p, job.run, job.step), clock, job.label)
    elif job.kind == "copy":  # an SFT->X run's first checkpoint is its parent's: reuse those episodes
        src, dst = eval_file(p, job.run.parent, job.step, job.part), eval_file(p, job.run, job.step, job.part)
        if not dst.is_file():
            execute(Job("eval", job.run.parent, job.step, job.part, job.conditions), p, clock)
            dst.parent.mkdir(parents=True, exist_ok=True)
            _write_json(dst.parent / "summary.json", {"step": job.step, "copied_from": str(src)})
            shutil.copyfile(src, dst.with_suffix(".tmp"))
            os.replace(dst.with_suffix(".tmp"), dst)
    elif job.kind == "sweep":
        if (p.out / "severity.json").is_file() or p.severity_override:
            return
        while True:  # rounds: every axis's next severity in one rollout call
            todo = [(a, s) for a in SHIFT_AXES for s in sweep_todo(p, a)]
            if not todo:
                break
            before = sweep_rates(p)
            specs = [sp for a, sev in todo for sp in episode_specs(p, [a], p.sweep_init_states, {a: sev})]
            rollout(p, job.run, job.step, specs, sweep_file(p), clock, job.label)
            if sweep_rates(p) == before:  # every episode of the round ended with an error: do not spin
                raise RuntimeError(f"sweep: a round completed no episode ({todo}); see the errors in {sweep_file(p)}")
        print(f"[sweep] chosen severities: {freeze_severities(p)}", flush=True)
    elif job.kind == "final":  # gray, blur and substitution of each view, the shift axes at the sweep's severities
        specs = episode_specs(p, job.conditions, p.init_states, severities(p))
        rollout(p, job.run, job.step, specs, eval_file(p, job.run, job.step, job.part), clock, job.label)
    else:
        raise ValueError(f"job kind: unknown {job.kind!r}")


# Paired training: a training run uses one core (the preset's small CNN, one thread, no data workers), so on a machine
# with two or more cores the next independent training runs beside it in a second process. Each process trains
# single-threaded exactly as it would alone (the quick test rebuilds a partner run in-process and finds its log equal
# value for value), so pairing changes when a run is trained, never what it learns. Rollouts are not paired: their
# workers already use every core.
def partner_for(jobs: Sequence[Job], i: int, p: Protocol) -> Job | None:
    """The first training after ``jobs[i]`` that can run beside it: not trained yet, and its start (the parent's
    checkpoint at K, for an SFT->X run) already here or in the stash (a partner never rebuilds)."""
    for j in jobs[i + 1 :]:
        if j.kind != "train" or j.run == jobs[i].run or trained(j.run, p):
            continue
        parent = j.run.parent
        if parent is not None and not (
            trained(parent, p)
            and (checkpoint(parent, p, p.sft_steps).is_file() or stash_file(p, parent, p.sft_steps).is_file())
        ):
            continue
        return j
    return None


def train_pair(job: Job, partner: Job, p: Protocol, clock: Clock, argv: Sequence[str]) -> None:
    """Train ``job`` here and ``partner`` in a second process (``--train-one``) at the same time."""
    check_data(p)  # demos generated (if missing) and checked once, before two processes read them
    steps = remaining(job, p)[0] + remaining(partner, p)[0]
    cmd = [sys.executable, str(Path(__file__).resolve()), *argv, "--train-one", partner.run.key]
    print(f"[train] {partner.run.key}: in a second process, beside {job.run.key}", flush=True)
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd)
    try:
        execute(job, p, Clock())  # the pair's wall time is what the estimate needs (below)
    except BaseException:
        child.terminate()  # the partner resumes from its last checkpoint when the study runs again
        child.wait()
        raise
    rc = child.wait()
    if rc != 0:
        raise RuntimeError(f"train {partner.run.key} (the second process beside {job.run.key}) exited with code {rc}")
    dt = time.perf_counter() - t0
    clock.train_s += dt
    clock.train_steps += steps
    print(f"[train] {job.run.key} + {partner.run.key}: {steps} steps in {dt:.0f} s", flush=True)


def is_done(job: Job, p: Protocol) -> bool:
    """Nothing left of ``job`` (a copy job: its episodes are in place)."""
    if job.kind == "copy":
        return eval_file(p, job.run, job.step, job.part).is_file()
    return remaining(job, p) == (0, 0)


def remaining(job: Job, p: Protocol) -> tuple[int, int]:
    """(training steps, episodes) still to do for ``job`` (the sweep counts its unmeasured severities)."""
    if job.kind == "train":
        if trained(job.run, p):
            return 0, 0
        steps = last_step(job.run, p) - offset(job.run, p)
        ckpts = sorted((p.out / job.run.key / "checkpoints").glob("step*.ckpt"))
        done = int(ckpts[-1].stem[4:]) if ckpts else 0
        return max(steps - done, 0), 0
    if job.kind == "copy":
        return 0, 0  # no rollout: the parent's eval job counts those episodes
    if job.kind == "sweep":
        if (p.out / "severity.json").is_file() or p.severity_override:
            return 0, 0
        n = len(p.tasks) * len(p.sweep_init_states)
        measured = sweep_rates(p)
        left = sum(1 for a in SHIFT_AXES for s in p.severities if s not in measured.get(a, {}))
        return 0, n * min(left, 3 * len(SHIFT_AXES))  # the floor rule usually stops an axis by severity 3
    if job.kind == "seen":
        n = len(p.tasks) * len(p.seen_init_states)
        return 0, max(n - len(done_keys(seen_file(p, job.run, job.step))), 0)
    n = len(p.tasks) * len(p.init_states) * len(job.conditions)
    return 0, max(n - len(done_keys(eval_file(p, job.run, job.step, job.part))), 0)


def rebuilds_needed(jobs: Sequence[Job], p: Protocol) -> list[Run]:
    """Finished runs whose lost checkpoints the remaining ``jobs`` need (see :func:`rebuild`), parents first."""
    need: list[Run] = []

    def add(owner: Run, global_step: int) -> None:
        lost = not checkpoint(owner, p, global_step).is_file() and not stash_file(p, owner, global_step).is_file()
        if trained(owner, p) and lost and owner not in need:
            if owner.parent is not None:
                add(owner.parent, p.sft_steps)
            need.append(owner)

    for (_, step), owner in pending_checkpoints(jobs, p).items():
        add(owner, step)
    return need


def estimate(jobs: Sequence[Job], p: Protocol, clock: Clock) -> tuple[float, int, int]:
    steps = sum(last_step(r, p) - offset(r, p) for r in rebuilds_needed(jobs, p))
    episodes = 0
    for j in jobs:
        s, e = remaining(j, p)
        steps, episodes = steps + s, episodes + e
    return steps * clock.s_per_step + episodes * clock.s_per_episode, steps, episodes


# ------------------------------------------------------------------------------------------------ report
def report(p: Protocol, runs: Sequence[Run], progress: dict[str, Any] | None = None) -> dict[str, Any]:
    """Rebuild ``<out>/report`` (the library's report on every run with episodes) and ``<out>/summary.json``."""
    from lightning_vrob.report import load_run, write_report

    loaded = []
    for r in runs:
        d = p.out / r.key
        if not (d / "eval").is_dir():
            continue
        data = load_run(d, r.key)
        if offset(r, p) and not data.metrics.empty:  # the CSV log counts the run's own steps; report global ones
            data.metrics["step"] = data.metrics["step"] + offset(r, p)
        loaded.append(data)
    if progress is None:  # --report: keep what the last working process recorded (its clock included)
        progress = recorded_progress(p.out / "summary.json")
    summary: dict[str, Any] = {"protocol": p.describe(), "progress": progress, "sweep": {}}
    for axis, by_sev in sweep_rates(p).items():
        summary["sweep"][axis] = {str(s): v for s, v in sorted(by_sev.items())}
    sev_path = p.out / "severity.json"
    summary["seen"] = {}
    for f in sorted((p.out / "seen").glob("*/step=*.jsonl")):
        st = success_stats(records(f)).get("clean", {}).get(POOLED)
        if st is not None:
            summary["seen"][f"{f.parent.name}@{f.stem[5:]}"] = {"k": st.successes, "n": st.completed, "rate": st.rate,
                                                                "lo": st.interval[0], "hi": st.interval[1]}  # fmt: skip
    summary["severity"] = json.loads(sev_path.read_text()) if sev_path.is_file() else None
    if loaded:
        baseline = "sft_s0" if any(d.name == "sft_s0" for d in loaded) else None
        at_views = {r.key: r.attacked for r in runs if any(d.name == r.key for d in loaded)}
        have = {d.name for d in loaded}
        across: dict[str, list[tuple[str, str]]] = {}  # a method with >= 2 seeds against each seed's own SFT
        for r in runs:
            if r.name != "sft" and not r.control and r.key in have and Run("sft", r.seed).key in have:
                across.setdefault(r.name, []).append((r.key, Run("sft", r.seed).key))
        across = {m: pairs for m, pairs in across.items() if len(pairs) > 1}
        written = write_report(
            loaded, p.out / "report", baseline=baseline, at_views=at_views, across_seeds=across or None
        )
        summary["report"] = {k: str(v) for k, v in written.items()}
        # A method is compared with the SFT of its own seed (an SFT->X run starts from it; McNemar pairs episodes,
        # not trainings), so every later seed with an SFT run and another run gets report/seed<k>/ (no plots).
        seed_of = {r.key: r.seed for r in runs}
        for seed in sorted({seed_of[d.name] for d in loaded} - {0}):
            mine = [d for d in loaded if seed_of[d.name] == seed]
            sft = f"sft_s{seed}"
            if len(mine) > 1 and any(d.name == sft for d in mine):
                views = {k: v for k, v in at_views.items() if seed_of[k] == seed}
                sub = write_report(mine, p.out / "report" / f"seed{seed}", baseline=sft, at_views=views, plots=False)
                summary["report"].update({f"seed{seed}/{k}": str(v) for k, v in sub.items()})
        # The swap-vs-dropout table (the paper's appendix): each Dropout run against the Swap run it matches (same
        # seed, same continuation, the view swapped instead of blacked out), paired by episode
        # and the budget table: each budget arm against the SFT->Swap run of its seed (same start, 25 % for N - K)
        by_name = {d.name: d for d in loaded}
        for table, matched in (("swap_vs_dropout", MATCHED_SWAP), ("swap_budget", MATCHED_BUDGET)):
            for arm, swap in matched.items():
                for seed in sorted({r.seed for r in runs if r.name == arm}):
                    d, s = by_name.get(f"{arm}_s{seed}"), by_name.get(f"{swap}_s{seed}")
                    if d is None or s is None:
                        continue
                    views = {k: at_views[k] for k in (s.name, d.name) if k in at_views}
                    sub = write_report(
                        [s, d], p.out / "report" / table / d.name, baseline=s.name, at_views=views, plots=False
                    )
                    summary["report"].update({f"{table}/{d.name}/{k}": str(v) for k, v in sub.items()})
    _write_json(p.out / "summary.json", summary)
    return summary


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


def check_same_preset(p: Protocol) -> None:
    """Refuse to resume a study whose recorded preset differs from the current one (its runs would mix configs)."""
    path = p.out / "summary.json"
    if not path.is_file():
        return
    recorded = json.loads(path.read_text()).get("protocol", {}).get("preset_config")
    current = study_preset(p.out, p.encoder)
    if recorded is not None and recorded != current:
        changed = sorted(
            f"{g}.{k}" for g in set(recorded) | set(current)
            for k in set(recorded.get(g, {})) | set(current.get(g, {}))
            if recorded.get(g, {}).get(k) != current.get(g, {}).get(k)
        )  # fmt: skip
        raise SystemExit(
            f"--out {p.out}: this study ran on another {PRESET.name} (changed: {', '.join(changed)}); "
            "use a new --out or restore the preset"
        )


# ------------------------------------------------------------------------------------------------ main
def parse_args(argv: Sequence[str] | None) -> tuple[Protocol, argparse.Namespace]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None,
                    help=f"results folder (default {DEFAULT_OUT.relative_to(REPO)}: committed, checkpoints "
                         f"git-ignored; --quick: {QUICK_OUT.relative_to(REPO)})")  # fmt: skip
    ap.add_argument("--quick", action="store_true",
                    help="every stage at toy size: 3 runs x 50 steps (SFT->X from step 25) on 4 demos, 1 task x 1 "
                         "init state, 16-step episodes, severities 1 and 3")  # fmt: skip
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--sft-steps", type=int, default=2000, help="SFT steps before the SFT->X continuations")
    ap.add_argument("--ckpt-every", type=int, default=1000)
    ap.add_argument("--eval-steps", type=int, nargs="+", default=[2000, 4000, 5000])
    ap.add_argument(
        "--seeds", type=int, default=None, help="seeds of the main comparison (default 3; 2 for a new --encoder)"
    )
    ap.add_argument("--encoder", choices=sorted(ENCODERS), default="cnn",
                    help="the policies' encoder: cnn (v2, every run) or mobilenet (a v3 study of its own at the preset's "
                         f"render detail: SFT, Direct AT, SFT->Swap per seed, v2's frozen severities, default --out "
                         f"{V3_OUT.relative_to(REPO)}; its SFT seed 0 must first reach {MIN_SFT_CLEAN * 100:.0f}%% clean)")  # fmt: skip
    ap.add_argument("--tasks", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--init-states", type=int, nargs="+", default=list(range(30, 40)))
    ap.add_argument("--sweep-init-states", type=int, nargs="+", default=list(range(30, 35)))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--severity", type=json.loads, default=None,
                    help="JSON axis -> severity: skip the sweep and use these")  # fmt: skip
    ap.add_argument("--only", nargs="*", default=None, help="run keys (e.g. sft_s0 direct_at_s0); default: all")
    ap.add_argument("--max-jobs", type=int, default=None, help="stop after this many jobs that did work")
    ap.add_argument("--plan", action="store_true", help="print the jobs, what is left and the estimate; run nothing")
    ap.add_argument("--report", action="store_true", help="only rebuild the report and summary.json")
    ap.add_argument("--parallel-train", type=int, choices=(1, 2), default=2 if (os.cpu_count() or 1) >= 2 else 1,
                    help="trainings at a time (2: the next independent training runs beside the current one in a "
                         "second process; each trains single-threaded either way). Default: 2 with >= 2 cores")  # fmt: skip
    ap.add_argument("--train-one", metavar="RUN", default=None, help=argparse.SUPPRESS)  # the second process
    a = ap.parse_args(argv)
    new_encoder = a.encoder != "cnn"
    if new_encoder and a.severity is None and (DEFAULT_OUT / "severity.json").is_file():  # v2's frozen choice
        a.severity = {ax: c["severity"] for ax, c in json.loads((DEFAULT_OUT / "severity.json").read_text()).items()}
    kw: dict[str, Any] = dict(
        out=a.out if a.out is not None else V3_OUT if new_encoder else DEFAULT_OUT, steps=a.steps, sft_steps=a.sft_steps, ckpt_every=a.ckpt_every, eval_steps=tuple(a.eval_steps),
        tasks=tuple(a.tasks), init_states=tuple(a.init_states), sweep_init_states=tuple(a.sweep_init_states),
        workers=a.workers, seeds=a.seeds if a.seeds is not None else 2 if new_encoder else 3,
        severity_override=a.severity, encoder=a.encoder,
    )  # fmt: skip
    # --quick: one task, so its demos are generated in this process (a generation worker would run nothing in
    # parallel, only import the simulator again, ~8 s in every training process)
    if a.quick:
        kw.update(
            out=QUICK_OUT if a.out is None else a.out.with_name(a.out.name + "_quick"), steps=50, sft_steps=25, ckpt_every=25, eval_steps=(25, 50),
            tasks=(0,), init_states=(30,), sweep_init_states=(30,), seen_init_states=(1,), severities=(1, 3), max_steps=16, seeds=1,
            episodes_per_task=4, generate_workers=1, min_sft_clean=0.0,
        )  # fmt: skip
    kw["substitution"] = new_encoder and len(kw["tasks"]) >= 2  # --quick: one task, no other task's frame to show
    try:
        return Protocol(**kw), a
    except ValueError as err:
        ap.error(str(err))
        raise  # unreachable: ap.error exits


def main(argv: Sequence[str] | None = None, *, on_job: Callable[[Job], None] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p, a = parse_args(argv)
    runs = study_runs(p)
    if a.quick:
        runs = [r for r in runs if r.name in ("sft", "direct_at", "sft_swap")]
    if a.only:
        unknown = sorted(set(a.only) - {r.key for r in runs})
        if unknown:
            raise SystemExit(f"--only: unknown run keys {unknown}; the runs are {[r.key for r in runs]}")
        runs = [r for r in runs if r.key in a.only]
    check_same_preset(p)
    jobs = plan(p, runs)
    clock = Clock.from_summary(p.out / "summary.json")
    if a.report:
        print(json.dumps(report(p, runs), indent=1, default=str)[:4000])
        return 0
    total, steps, eps = estimate(jobs, p, clock)
    print(f"[plan] {len(jobs)} jobs; left: {steps} training steps, ~{eps} episodes, ~{total / 60:.0f} min at "
          f"{clock.s_per_step:.3f} s/step and {clock.s_per_episode:.1f} s/episode", flush=True)  # fmt: skip
    if a.plan:
        for r in rebuilds_needed(jobs, p):
            print(f"  rebuild {r.key:<36} left: {last_step(r, p) - offset(r, p)} steps (its checkpoints are missing)")
        for j in jobs:
            s, e = remaining(j, p)
            print(f"  {j.label:<44} left: {s} steps, {e} episodes")
        return 0
    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    if a.train_one is not None:  # the second process of a paired training: that run's training only
        one = next((j for j in jobs if j.kind == "train" and j.run.key == a.train_one), None)
        if one is None:
            raise SystemExit(f"--train-one: {a.train_one!r} is not a training run of this plan")
        execute(one, p, Clock())
        return 0
    whole = plan(p, study_runs(p)) if a.only else None  # --only: the stash the other runs need stays
    sync_stash(jobs, p, whole)  # what an interrupted process left unstashed
    t_start, worked = time.perf_counter(), 0
    for i, job in enumerate(jobs):
        # A done job is skipped, a copy or the finished sweep too: each job run ends with a full report (~1.5 min),
        # so re-running the no-op ones cost every resume ~10 min before its first rollout
        if is_done(job, p):
            continue
        stop = encoder_gate(p) if job.run.key != "sft_s0" else None
        if stop:
            print(f"[gate] {stop}", flush=True)
            break
        partner = partner_for(jobs, i, p) if job.kind == "train" and a.parallel_train > 1 else None
        if partner is not None:
            train_pair(job, partner, p, clock, argv)
        else:
            execute(job, p, clock)
        worked += 1
        if on_job is not None:
            on_job(job)
        left, _, _ = estimate(jobs[i + 1 :], p, clock)
        elapsed = time.perf_counter() - t_start
        done = sum(1 for j in jobs if is_done(j, p))  # not i + 1: jobs later in the plan may be done already
        progress = {"last_job": job.label, "jobs_done": done, "jobs": len(jobs), "elapsed_s": round(elapsed),
                    "left_s_estimate": round(left), "s_per_step": clock.s_per_step,
                    "s_per_episode": clock.s_per_episode, "clock": clock.state()}  # fmt: skip
        sync_stash(jobs, p, whole)
        report(p, runs, progress)
        print(f"[progress] {done}/{len(jobs)} jobs done ({job.label}); {elapsed / 60:.1f} min elapsed, ~{left / 60:.0f} min "
              f"left", flush=True)  # fmt: skip
        if a.max_jobs is not None and worked >= a.max_jobs:
            break
    finished = all(is_done(j, p) for j in jobs)
    report(p, runs, {"finished": finished, "elapsed_s": round(time.perf_counter() - t_start), "clock": clock.state()})
    print(f"[done] {time.perf_counter() - t_start:.0f} s; report in {p.out / 'report'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
