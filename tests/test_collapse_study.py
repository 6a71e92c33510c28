"""The closed-loop study script (benchmarks/collapse_study.py): its plan, severity sweep rule and resumability.

The pure parts run in the default suite; ``test_quick_study_runs_every_stage`` runs ``--quick`` end to end on the
real simulator (every stage: training, checkpoint rollouts, the copy of a shared checkpoint, the sweep, the final
conditions, the report) and then again to check that a rerun does no work.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("_vrob_collapse_study", ROOT / "benchmarks" / "collapse_study.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve string annotations through it
    spec.loader.exec_module(mod)
    return mod


def _rates(**by_sev: tuple[int, int]) -> dict[int, dict[str, float]]:
    return {int(s[1:]): {"k": k, "n": n, "rate": k / n} for s, (k, n) in by_sev.items()}


def test_choose_severity_prefers_the_band_nearest_half(study):
    assert study.choose_severity(_rates(s1=(18, 20), s2=(12, 20), s3=(5, 20))) == (2, "in band")
    # a tie in distance from 50 %: the milder severity
    assert study.choose_severity(_rates(s1=(14, 20), s2=(6, 20)))[0] == 1
    sev, why = study.choose_severity(_rates(s1=(20, 20), s2=(19, 20)))
    assert sev == 2 and why.startswith("no severity in band")
    sev, why = study.choose_severity(_rates(s1=(1, 20), s2=(0, 20)))
    assert sev == 1 and "0.05" in why
    assert study.choose_severity({}) == (None, "not measured")


def _write_sweep(study, p, axis: str, sev: int, k: int, n: int) -> None:
    path = study.sweep_file(p)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [
        {"suite": "libero_spatial", "task_id": 0, "init_state": 30 + i, "condition": axis, "seed": i,
         "severity": sev, "success": i < k, "steps": 10, "wall_s": 1.0, "error": ""}
        for i in range(n)
    ]  # fmt: skip
    with path.open("a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))


def test_sweep_goes_up_until_the_floor_and_freezes_the_choice(study, tmp_path):
    p = study.Protocol(out=tmp_path, tasks=(0,), sweep_init_states=tuple(range(30, 35)))
    assert study.sweep_todo(p, "camera") == [1]
    _write_sweep(study, p, "camera", 1, 4, 5)
    assert study.sweep_todo(p, "camera") == [2]
    _write_sweep(study, p, "camera", 2, 0, 5)
    assert study.sweep_todo(p, "camera") == []  # 0/5 at severity 2: 3-5 are not run
    _write_sweep(study, p, "camera", 3, 2, 3)  # an interrupted severity counts as not done
    assert study.sweep_rates(p)["camera"][3]["n"] == 3
    with pytest.raises(RuntimeError, match="sweep: no measurement for axis 'robot'"):
        study.freeze_severities(p)
    for axis in study.SHIFT_AXES[1:]:
        _write_sweep(study, p, axis, 1, 3, 5)
    choice = study.freeze_severities(p)
    assert choice["camera"]["severity"] == 3 and choice["robot"]["severity"] == 1  # 2/3 is the nearest 50 %
    assert study.severities(p) == {a: c["severity"] for a, c in choice.items()}


def test_severities_need_the_finished_sweep_or_an_override(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    with pytest.raises(RuntimeError, match="severity sweep has not finished"):
        study.severities(p)
    p = study.Protocol(out=tmp_path, severity_override={"camera": 2})
    assert study.severities(p) == {"camera": 2}


def test_plan_finishes_the_main_comparison_first(study, tmp_path):
    p = study.Protocol(out=tmp_path, seeds=2)
    jobs = study.plan(p, study.all_runs(2))
    labels = [j.label for j in jobs]
    assert labels[:11] == [
        "train sft_s0", "eval sft_s0 @5000 views", "seen sft_s0 @5000 seen", "train direct_at_s0",
        "eval direct_at_s0 @5000 views", "train sft_swap_s0", "eval sft_swap_s0 @5000 views",
        "train only_wrist_s0", "eval only_wrist_s0 @5000 views", "train only_third_s0", "eval only_third_s0 @5000 views",
    ]  # fmt: skip
    # the single-view controls: their last checkpoint's view interventions only (no finals, no curve points)
    assert [x for x in labels if "only_" in x] == labels[7:11]
    # the first SFT->X checkpoint is the SFT one: copied, not rolled out again
    assert "copy sft_swap_s0 @2000 views" in labels and "eval sft_swap_s0 @2000 views" not in labels
    assert labels.index("sweep sft_s0 @5000 sweep") < labels.index("final sft_s0 @5000 final")
    assert labels.index("final sft_swap_s0 @5000 final") < labels.index("eval sft_s0 @4000 views")
    assert labels.index("eval sft_swap_s0 @4000 views") < labels.index("train sft_s1")
    # the other runs: every one's black-outs (the attack-placement pair's too) before any of their finals
    assert labels.index("eval direct_at4_s0 @5000 views") < labels.index("final sft_at_s0 @5000 final")
    # the View Dropout ablation, added after v2's 16 runs had finished: last, its black-outs before its finals
    assert labels.index("eval direct_at4_s0 @4000 views") < labels.index("train sft_dropout_s0")
    assert labels.index("eval sft_atdropout_s0 @5000 views") < labels.index("final sft_dropout_s0 @5000 final")
    # the budget arms, added after the Dropout runs: after them, every one's black-outs before any of their finals
    assert labels.index("eval sft_atdropout_s0 @4000 views") < labels.index("train sft_swap50_s0")
    assert labels.index("eval sft_swaplong_s1 @8000 views") < labels.index("final sft_swap50_s0 @5000 final")
    assert labels[-1] == "eval sft_swaplong_s1 @5000 views"
    assert len(labels) == len(set(labels))
    # an SFT->X run alone still trains its parent first
    only = [j.label for j in study.plan(p, [r for r in study.all_runs(1) if r.key == "sft_swap_s0"])]
    assert only[:2] == ["train sft_s0", "train sft_swap_s0"]
    # ... and the sweep its final shift axes need
    assert only.index("sweep sft_s0 @5000 sweep") < only.index("final sft_swap_s0 @5000 final")


def test_a_training_is_paired_with_the_next_one_that_can_start(study, tmp_path):
    p = study.Protocol(out=tmp_path, seeds=2)
    jobs = study.plan(p, study.all_runs(2))
    at = {j.label: i for i, j in enumerate(jobs)}
    partner = lambda label: getattr(study.partner_for(jobs, at[label], p), "label", None)  # noqa: E731
    assert partner("train sft_s0") == "train direct_at_s0"
    # an SFT->X run starts from its parent's checkpoint at K: never beside a parent still training
    assert partner("train direct_at_s0") == "train only_wrist_s0"
    sft = study.Run("sft", 0)
    (tmp_path / "sft_s0").mkdir()
    (tmp_path / "sft_s0" / "summary.json").write_text("{}")  # trained, but its checkpoint at K is gone ...
    assert partner("train direct_at_s0") == "train only_wrist_s0"  # ... and a partner never rebuilds one
    study.stash_file(p, sft, p.sft_steps).parent.mkdir(parents=True)
    study.stash_file(p, sft, p.sft_steps).write_bytes(b"")  # in the stash: it can start
    assert partner("train direct_at_s0") == "train sft_swap_s0"
    for key in ("only_wrist_s0", "only_third_s0", "sft_s1", "direct_at_s1", "sft_swap_s0"):
        (tmp_path / key).mkdir()
        (tmp_path / key / "summary.json").write_text("{}")
    assert partner("train direct_at_s0") == "train sft_at_s0"  # sft_swap_s1's parent sft_s1 has no checkpoint
    assert partner("train direct_at4_s0") == "train sft_dropout_s0"
    assert partner("train sft_dropout_s0") == "train sft_atdropout_s0"  # not sft_dropout_s1: the same reason
    assert partner("train sft_atdropout_s0") == "train sft_swap50_s0"
    assert partner("train sft_swap50_s0") == "train sft_swaplong_s0"  # the seed-1 arms: sft_s1 has no checkpoint
    assert study.partner_for(jobs, at["train sft_swaplong_s1"], p) is None  # the last training: alone
    with pytest.raises(SystemExit, match="--train-one: 'sft_s9' is not a training run of this plan"):
        study.main(["--out", str(tmp_path), "--train-one", "sft_s9"])


def test_single_view_controls_black_out_one_view_on_every_training_step(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    runs = {r.key: r for r in study.all_runs(1)}
    for key, blacked in (("only_wrist_s0", "third"), ("only_third_s0", "wrist")):
        swap = study.recipe_configs(runs[key], p)["swap"]
        got = (swap.enabled, swap.prob, swap.mode, swap.views, swap.sample_prob)
        assert got == (True, 1.0, "dropout", blacked, 1.0)
        assert runs[key].attacked == f"none; {blacked} view black in training" and runs[key].parent is None
        (job,) = [j for j in study.plan(p, [runs[key]]) if j.kind == "eval"]  # its own input only
        assert job.conditions == (f"blackout_{blacked}",) and study.remaining(job, p) == (0, 40)


def test_the_dropout_ablation_matches_swap_but_blacks_the_view_out(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    runs = {r.key: r for r in study.all_runs(2)}
    g = lambda key, group: study.recipe_configs(runs[key], p)[group]  # noqa: E731
    for drop, swap in (("sft_dropout_s0", "sft_swap_s0"), ("sft_dropout_s1", "sft_swap_s1"),
                       ("sft_atdropout_s0", "sft_atswap_s0")):  # fmt: skip
        d, s = g(drop, "swap"), g(swap, "swap")
        assert (d.mode, s.mode) == ("dropout", "swap")
        assert (d.enabled, d.prob, d.views, d.sample_prob, d.exclusive_with_at) == (
            s.enabled, s.prob, s.views, s.sample_prob, s.exclusive_with_at
        )  # fmt: skip
        assert g(drop, "at") == g(swap, "at") and runs[drop].parent == runs[swap].parent
        assert runs[drop].attacked == runs[swap].attacked


def test_the_budget_arms_double_swap_or_its_continuation_from_the_same_sft(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    runs = {r.key: r for r in study.all_runs(2)}
    g = lambda key, group: study.recipe_configs(runs[key], p)[group]  # noqa: E731
    for seed in (0, 1):
        base, half, long = (f"{n}_s{seed}" for n in ("sft_swap", "sft_swap50", "sft_swaplong"))
        assert runs[half].parent == runs[long].parent == runs[base].parent == study.Run("sft", seed)
        assert (g(half, "swap").prob, g(long, "swap").prob, g(base, "swap").prob) == (0.5, 0.25, 0.25)
        assert g(half, "swap").mode == g(long, "swap").mode == "swap"
        # own steps after SFT's K = 2000: N - K = 3000, twice that for the long one
        steps = [g(k, "train").max_steps for k in (base, half, long)]
        assert steps == [3000, 3000, 6000]
        assert g(long, "train").init_from == g(base, "train").init_from
    jobs = study.plan(p, [runs["sft_s0"], runs["sft_swaplong_s0"]])
    mine = [(j.kind, j.step, j.part) for j in jobs if j.run.key == "sft_swaplong_s0"]
    # its last checkpoint gets the views and the finals; the protocol's N = 5000 is an earlier curve point
    assert mine == [("train", 0, ""), ("eval", 8000, "views"), ("final", 8000, "final"), ("copy", 2000, "views"),
                    ("eval", 4000, "views"), ("eval", 5000, "views")]  # fmt: skip
    train = next(j for j in jobs if j.kind == "train" and j.run.key == "sft_swaplong_s0")
    assert study.remaining(train, p) == (6000, 0)
    assert study.checkpoint(runs["sft_swaplong_s0"], p, 8000).name == "step006000.ckpt"


def test_a_partial_plan_keeps_the_stash_the_rest_of_the_study_needs(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    sft0, sft1 = study.Run("sft", 0), study.Run("sft", 1)
    for r in (sft0, sft1):
        (tmp_path / r.key).mkdir()
        (tmp_path / r.key / "summary.json").write_text("{}")  # trained, checkpoints only in the stash
    kept = study.stash_file(p, sft1, p.steps)
    kept.parent.mkdir(parents=True)
    kept.write_bytes(b"weights")
    part = [study.Job("eval", sft0, p.steps, "views", ("clean",))]
    whole = part + [study.Job("eval", sft1, p.steps, "views", ("clean",))]
    assert study.sync_stash(part, p, whole) == [kept] and kept.is_file()  # another run's episodes still need it
    study.sync_stash(part, p)  # without the whole plan: only what this part needs stays
    assert not kept.exists()


def test_a_new_encoder_is_a_study_of_its_own_gated_on_its_sft(study, tmp_path):
    p, _ = study.parse_args(["--encoder", "mobilenet", "--out", str(tmp_path)])
    assert (p.encoder, p.seeds) == ("mobilenet", 2)
    assert p.severity_override == {
        a: c["severity"] for a, c in json.loads((study.DEFAULT_OUT / "severity.json").read_text()).items()
    }
    model = study.recipe_configs(study.Run("sft", 0), p)["model"]
    assert (model.backbone, model.lr_backbone, model.lr_head) == ("mobilenet", 1e-4, 1e-3)
    assert p.describe()["preset_config"]["data"]["mesh_detail"] == 1000  # a new study: the preset's detail
    assert [r.key for r in study.study_runs(p)] == [
        f"{n}_s{s}" for s in (0, 1) for n in ("sft", "direct_at", "sft_swap")
    ]
    assert (
        study.parse_args([])[0].out == study.DEFAULT_OUT
        and study.parse_args(["--encoder", "mobilenet"])[0].out == study.V3_OUT
    )
    with pytest.raises(ValueError, match="--encoder: expected one of"):
        study.Protocol(out=tmp_path, encoder="resnet")
    # the gate: nothing until SFT seed 0's 40 clean episodes at N are in; then below 85 % stops the study
    assert study.encoder_gate(p) is None
    path = study.eval_file(p, study.Run("sft", 0), p.steps, "views")
    path.parent.mkdir(parents=True)
    specs = study.episode_specs(p, ["clean"], p.init_states, None)

    def write(k: int) -> None:
        rows = [{"suite": x.suite, "task_id": x.task_id, "init_state": x.init_state, "condition": "clean", "seed": x.seed,
                 "severity": None, "success": i < k, "steps": 5, "wall_s": 1.0, "error": ""} for i, x in enumerate(specs)]  # fmt: skip
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))

    write(33)
    assert "reached 33/40 held-out clean success at step 5000, below the 85%" in study.encoder_gate(p)
    write(34)
    assert study.encoder_gate(p) is None
    assert study.encoder_gate(study.Protocol(out=tmp_path)) is None  # v2's CNN: no gate
    quick, _ = study.parse_args(["--encoder", "mobilenet", "--quick", "--out", str(tmp_path)])
    assert quick.min_sft_clean == 0.0 and study.encoder_gate(dataclasses.replace(p, min_sft_clean=0.0)) is None


def test_a_new_study_has_the_substitution_condition_in_its_finals_from_a_fixed_bank(study, tmp_path, monkeypatch):
    from lightning_vrob.data.synthetic import write_synthetic_libero_suite

    v3, _ = study.parse_args(["--encoder", "mobilenet", "--out", str(tmp_path / "v3")])
    finals = [j for j in study.plan(v3, study.study_runs(v3)) if j.kind == "final"]
    runs = [f"{n}_s{s}" for s in (0, 1) for n in ("sft", "direct_at", "sft_swap")]
    # per seed: every run's view removals (gray, substituted) before any run's blur and shift axes
    assert [(j.run.key, j.part) for j in finals] == [(r, part) for s in (0, 3) for part in ("removals", "final")
                                                     for r in runs[s : s + 3]]  # fmt: skip
    assert {j.conditions for j in finals if j.part == "removals"} == {("gray_third", "gray_wrist", "swap_third",
                                                                       "swap_wrist")}  # fmt: skip
    rest = {j.conditions for j in finals if j.part == "final"}
    assert rest == {(*study.FINAL_VIEW_CONDITIONS[2:], *study.SHIFT_AXES)}
    assert sorted(v3.describe()["final_conditions"]) == sorted([*study.FINAL_VIEW_CONDITIONS,
                                                                *study.SUBSTITUTION_CONDITIONS, *study.SHIFT_AXES])  # fmt: skip
    v2, _ = study.parse_args(["--out", str(tmp_path / "v2")])  # recorded before it: substitution_v2.py's episodes
    assert not set(study.SUBSTITUTION_CONDITIONS) & set(v2.final_conditions)
    quick, _ = study.parse_args(["--encoder", "mobilenet", "--quick", "--out", str(tmp_path / "q")])
    assert not quick.substitution  # one task: no other task's frame to show
    with pytest.raises(ValueError, match=r"--tasks \[0\]: the substitution condition shows another task's demo"):
        dataclasses.replace(v3, tasks=(0,))

    # the bank: two of the study's own demos per task, seed 0, recorded once; a resume on other demos is refused
    demos = tmp_path / "demos"
    write_synthetic_libero_suite(demos, num_tasks=2, num_demos=3, length=6, image_size=8, init_states=[0, 1, 2],
                                 benchmark_suite="libero_spatial")  # fmt: skip
    monkeypatch.setattr(study, "demo_paths", lambda p: sorted(demos.glob("*.hdf5")))
    monkeypatch.setattr(study, "check_data", lambda p: {})
    monkeypatch.setattr(study, "_BANKS", {})
    bank = study.substitution_bank(v3)
    assert len(bank.episodes) == 4 and len({e.task for e in bank.episodes}) == 2
    assert json.loads((v3.out / "bank.json").read_text()) == bank.describe()
    assert study.substitution_bank(v3) is bank
    other = tmp_path / "other"
    write_synthetic_libero_suite(other, num_tasks=3, num_demos=3, length=6, image_size=8, init_states=[0, 1, 2],
                                 benchmark_suite="libero_spatial")  # fmt: skip
    monkeypatch.setattr(study, "demo_paths", lambda p: sorted(other.glob("*.hdf5")))
    monkeypatch.setattr(study, "_BANKS", {})
    with pytest.raises(SystemExit, match=rf"bank.json: this study's substitution episodes drew from bank "
                                         rf"{bank.fingerprint}"):  # fmt: skip
        study.substitution_bank(v3)


def _log(path: Path, rows: list[tuple[int, float | str, float | str]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "step,train/loss,val/loss,val/probe/seconds\n" + "".join(f"{s},{a},{b},{s * 0.37}\n" for s, a, b in rows)
    )
    return path


def test_a_rebuilt_run_must_reproduce_the_recorded_log(study, tmp_path):
    rows = [(9, 0.5, ""), (19, 0.25, ""), (19, "", 0.125)]
    recorded = _log(tmp_path / "rec" / "csv" / "metrics.csv", rows)
    same = _log(tmp_path / "new" / "csv" / "metrics.csv", rows)
    same.write_text(same.read_text().replace("0.37", "0.99"))  # timings may differ
    assert study.verify_reproduced(recorded, same, "sft_s0") == 3
    other = _log(tmp_path / "other.csv", [(9, 0.5, ""), (19, 0.2500001, ""), (19, "", 0.125)])
    with pytest.raises(RuntimeError, match=r"sft_s0: .*train/loss at step 19: recorded 0.25, rebuilt 0.2500001.*eval"):
        study.verify_reproduced(recorded, other, "sft_s0")
    shorter = _log(tmp_path / "short.csv", rows[:1] + rows[2:])
    with pytest.raises(RuntimeError, match="train/loss at 1 steps, the recorded one at 2"):
        study.verify_reproduced(recorded, shorter, "sft_s0")
    with pytest.raises(RuntimeError, match="no recorded training log"):
        study.verify_reproduced(tmp_path / "missing.csv", same, "sft_s0")


def test_lost_checkpoints_of_finished_runs_are_planned_for_a_rebuild(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    runs = {r.key: r for r in study.all_runs(1)}
    jobs = study.plan(p, [runs["sft_s0"], runs["sft_swap_s0"]])
    assert study.rebuilds_needed(jobs, p) == []  # nothing trained yet: training, not rebuilding
    for key in ("sft_s0", "sft_swap_s0"):  # both finished on another machine: records, no checkpoints
        (tmp_path / key).mkdir()
        (tmp_path / key / "summary.json").write_text("{}")
    assert study.rebuilds_needed(jobs, p) == [runs["sft_s0"], runs["sft_swap_s0"]]  # the parent first
    _, steps, _ = study.estimate(jobs, p, study.Clock())
    assert steps == p.steps + (p.steps - p.sft_steps)
    ckpt = study.checkpoint(runs["sft_swap_s0"], p, p.steps)
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    # sft_swap's last checkpoint is there, but its earlier one (step 4000) and the parent's are not
    assert study.rebuilds_needed(jobs, p) == [runs["sft_s0"], runs["sft_swap_s0"]]
    with pytest.raises(FileNotFoundError, match="direct_at_s0: no checkpoint for global step 5000"):
        study.ensure_checkpoint(runs["direct_at_s0"], p, p.steps, study.Clock())  # not trained: nothing to rebuild


def test_the_stash_keeps_weights_only_copies_of_the_checkpoints_still_needed(study, tmp_path):
    import torch

    p = study.Protocol(out=tmp_path, tasks=(0,), init_states=(30,))
    sft = study.Run("sft", 0)
    jobs = [study.Job("train", sft), study.Job("eval", sft, p.steps, "views", ("clean",))]
    (tmp_path / "sft_s0").mkdir()
    (tmp_path / "sft_s0" / "summary.json").write_text("{}")  # trained
    ckpt = study.checkpoint(sft, p, p.steps)
    ckpt.parent.mkdir()
    weights = {"w": torch.arange(4.0)}
    torch.save({"state_dict": weights, "optimizer_states": [{"big": torch.zeros(1000)}], "global_step": 5000}, ckpt)
    stale = tmp_path / "stash" / "sft_s0" / "step=4000.pt.xz"  # a leftover nothing needs
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"")
    (stashed,) = study.sync_stash(jobs, p)
    assert stashed == tmp_path / "stash" / "sft_s0" / "step=5000.pt.xz" and not stale.exists()
    assert stashed.stat().st_size < ckpt.stat().st_size
    ckpt.unlink()  # a fresh clone: restored from the stash, no rebuild
    assert study.rebuilds_needed(jobs, p) == []
    assert study.ensure_checkpoint(sft, p, p.steps, study.Clock()) == ckpt
    kept = torch.load(ckpt, weights_only=True)
    assert set(kept) == {"state_dict", "global_step"} and torch.equal(kept["state_dict"]["w"], weights["w"])
    # once its episode is recorded nothing needs it: it leaves the stash
    spec = study.episode_specs(p, ["clean"], p.init_states, None)[0]
    row = {"suite": spec.suite, "task_id": spec.task_id, "init_state": spec.init_state, "condition": "clean",
           "seed": spec.seed, "severity": None, "success": True, "steps": 5, "wall_s": 1.0, "error": ""}  # fmt: skip
    path = study.eval_file(p, sft, p.steps, "views")
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(row) + "\n")
    assert study.sync_stash(jobs, p) == [] and not stashed.exists()


def _demo_file(path: Path, actions: list[np.ndarray]) -> Path:
    import h5py

    with h5py.File(path, "w") as f:
        for i, a in enumerate(actions):
            f.create_dataset(f"data/demo_{i}/actions", data=a)
            f.create_dataset(f"data/demo_{i}/obs/agentview_rgb", data=np.full((len(a), 2, 2, 3), i, np.uint8))
    return path


def test_every_training_must_read_the_demos_the_study_recorded(study, tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    acts = [rng.normal(size=(5, 7)) for _ in range(3)]
    a = _demo_file(tmp_path / "task_a_demo.hdf5", acts)
    b = _demo_file(tmp_path / "task_b_demo.hdf5", acts[::-1])
    fp = study.fingerprint([a, b], 2)
    assert set(fp) == {a.name, b.name} and fp[a.name] != fp[b.name]
    _demo_file(a, acts[:2] + [acts[2] + 1.0])  # a third demo that is not read does not count
    assert study.fingerprint([a, b], 2) == fp and study.fingerprint([a], None)[a.name] != fp[a.name]

    out = tmp_path / "study"
    p = study.Protocol(out=out)
    monkeypatch.setattr(study, "demo_paths", lambda p: [a, b])
    monkeypatch.setattr(study, "_DATA_CHECKED", {})
    first = study.check_data(p)  # the study's first training records what it reads
    assert json.loads((out / "data.json").read_text())["sha256"] == first
    changed = acts[:1] + [acts[1] * 1.0001, acts[2]]
    _demo_file(a, changed)  # another machine's generation: a demo that differs in one array
    monkeypatch.setattr(study, "_DATA_CHECKED", {})
    with pytest.raises(SystemExit, match=r"not the ones this study's runs trained on \(differ: task_a_demo.hdf5\)"):
        study.check_data(p)


def test_sft_continuations_use_global_steps(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    swap = next(r for r in study.all_runs(1) if r.key == "sft_swap_s0")
    assert study.checkpoint(swap, p, 2000) == tmp_path / "sft_s0" / "checkpoints" / "step002000.ckpt"
    assert study.checkpoint(swap, p, 5000) == tmp_path / "sft_swap_s0" / "checkpoints" / "step003000.ckpt"
    cfg = study.recipe_configs(swap, p)
    assert cfg["train"].max_steps == 3000 and cfg["train"].init_from.endswith("sft_s0/checkpoints/step002000.ckpt")
    assert cfg["swap"].enabled and cfg["swap"].prob == 0.25 and not cfg["at"].enabled
    assert cfg["data"].seed == 0 and cfg["train"].seed == 0 and not cfg["rollout"].enabled


def test_help_lists_every_option(study, capsys):
    with pytest.raises(SystemExit) as exit_:
        study.parse_args(["--help"])
    assert exit_.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    assert "--encoder" in out and "must first reach 85% clean" in out


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--sft-steps", "6000"], "--sft-steps"),
        (["--eval-steps", "2000", "4500", "5000"], "--eval-steps"),
        (["--eval-steps", "2000", "4000"], "must include the last step"),
    ],
)
def test_bad_protocol_is_a_usage_error(study, argv, match, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        study.main([*argv, "--out", str(tmp_path), "--plan"])
    assert exc.value.code == 2 and match in capsys.readouterr().err


def test_unknown_run_key_is_refused(study, tmp_path):
    with pytest.raises(SystemExit, match="--only: unknown run keys \\['sft_s9'\\]"):
        study.main(["--out", str(tmp_path), "--only", "sft_s9", "--plan"])


@pytest.mark.slow
@pytest.mark.sim
def test_quick_study_runs_every_stage(study, tmp_path, capsys):
    out = tmp_path / "study"
    kinds: list[str] = []
    # one rollout worker: each rollout here is 1-13 episodes of 16 steps, which cost less than building a worker's
    # env (~3 s of CPU); a second worker builds a second env, and on 2 shared cores that took longer than it saved
    argv = ["--quick", "--out", str(out), "--workers", "1", "--only", "sft_s0", "direct_at_s0", "sft_swap_s0"]
    n, k = 50, 25  # the quick protocol: N steps, SFT->X runs from SFT step K
    assert study.main(argv, on_job=lambda j: kinds.append(j.kind)) == 0
    assert "[train] direct_at_s0: in a second process, beside sft_s0" in capsys.readouterr().out  # paired
    quick = tmp_path / "study_quick"
    assert {"train", "eval", "copy", "seen", "sweep", "final"} <= set(kinds)
    summary = json.loads((quick / "summary.json").read_text())
    assert (summary["protocol"]["steps"], summary["protocol"]["sft_steps"]) == (n, k)
    assert set(summary["severity"]) == set(study.SHIFT_AXES)
    for key in ("sft_s0", "direct_at_s0", "sft_swap_s0"):
        views = (quick / key / "eval" / f"step={n}" / "views.jsonl").read_text().splitlines()
        assert len(views) == len(study.CHECKPOINT_CONDITIONS)
        final = [json.loads(r) for r in (quick / key / "eval" / f"step={n}" / "final.jsonl").read_text().splitlines()]
        chosen = {a: summary["severity"][a]["severity"] for a in study.SHIFT_AXES}
        assert {r["condition"]: r["severity"] for r in final if r["condition"] in chosen} == chosen
        assert {r["condition"] for r in final} == {*study.FINAL_VIEW_CONDITIONS, *study.SHIFT_AXES}
    assert (quick / "sft_swap_s0" / "eval" / f"step={k}" / "views.jsonl").read_bytes() == (
        quick / "sft_s0" / "eval" / f"step={k}" / "views.jsonl"
    ).read_bytes()
    table = (quick / "report" / "table.md").read_text()
    assert "sft_swap_s0" in table and "Attack placement" in table and "global_step" not in table
    assert summary["seen"][f"sft_s0@{n}"]["n"] == 1
    # a rerun finds everything done: no job runs (copies and the sweep included), no training, no episode
    capsys.readouterr()
    kinds.clear()
    assert study.main(argv, on_job=lambda j: kinds.append(j.kind)) == 0
    assert "[train]" not in capsys.readouterr().out and kinds == []
    assert json.loads((quick / "summary.json").read_text())["progress"]["finished"] is True
    # a fresh clone: the records came with it, the checkpoints (git-ignored) did not. Direct AT's last final episode
    # is still to do: the run is trained again, reproduces its log, and only that episode is rolled out. Direct AT
    # was trained in the second process beside SFT; the rebuild trains it alone, in this one: the same log value
    # for value, so pairing changes nothing a run learns
    for ckpt in (quick / "direct_at_s0" / "checkpoints").glob("*.ckpt"):
        ckpt.unlink()
    final_path = quick / "direct_at_s0" / "eval" / f"step={n}" / "final.jsonl"
    lines = final_path.read_text().splitlines(keepends=True)
    final_path.write_text("".join(lines[:-1]))
    assert study.main(argv) == 0
    out = capsys.readouterr().out
    assert "[rebuild] direct_at_s0" in out and "reproduces the recorded one" in out and "[train]" not in out
    # the same policy: the episode rolled out again ends as it did the first time (timings aside)
    outcome = lambda rows: sorted((r["condition"], r["init_state"], r["success"], r["steps"]) for r in rows)  # noqa: E731
    assert outcome(map(json.loads, final_path.read_text().splitlines())) == outcome(map(json.loads, lines))
    assert (quick / "direct_at_s0" / "checkpoints" / f"step{n:06d}.ckpt").is_file()
    assert not (quick / study.REBUILD_DIR / "direct_at_s0").exists()


def test_episodes_without_an_outcome_are_run_again(study, tmp_path):
    path = tmp_path / "views.jsonl"
    base = {"suite": "libero_spatial", "task_id": 0, "condition": "clean", "seed": 0, "severity": None,
            "success": False, "steps": 3, "wall_s": 1.0}  # fmt: skip
    rows = [{**base, "init_state": 30, "error": ""}, {**base, "init_state": 31, "error": "worker died"}]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"suite": "libero_sp')  # + a torn last line
    assert study.done_keys(path) == {"libero_spatial/0/30/clean/-/0"}


def test_a_study_refuses_to_resume_on_a_changed_preset(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    study.check_same_preset(p)  # nothing recorded yet
    described = p.describe()
    described["preset_config"]["data"]["episodes_per_task"] = -1
    (tmp_path / "summary.json").write_text(json.dumps({"protocol": described}))
    with pytest.raises(SystemExit, match="changed: data.episodes_per_task"):
        study.main(["--out", str(tmp_path), "--plan"])


def test_a_sweep_round_that_completes_nothing_stops(study, tmp_path, monkeypatch):
    p = study.Protocol(out=tmp_path, tasks=(0,), sweep_init_states=(30,))
    monkeypatch.setattr(study, "rollout", lambda *a, **k: None)  # a round whose every episode crashed
    with pytest.raises(RuntimeError, match="sweep: a round completed no episode"):
        study.execute(study.Job("sweep", study.Run("sft", 0), p.steps, "sweep", study.SHIFT_AXES), p, study.Clock())


def test_a_resumed_study_projects_from_the_rates_it_measured(study, tmp_path):
    clock = study.Clock()
    assert (clock.s_per_step, clock.s_per_episode) == (study.DEFAULT_S_PER_STEP, study.DEFAULT_S_PER_EPISODE)
    clock.train_s, clock.train_steps, clock.eval_s, clock.episodes = 500.0, 1000, 1150.0, 100
    (tmp_path / "summary.json").write_text(json.dumps({"progress": {"clock": clock.state()}}))
    resumed = study.Clock.from_summary(tmp_path / "summary.json")
    assert (resumed.s_per_step, resumed.s_per_episode) == (0.5, 11.5)
    (tmp_path / "summary.json").write_text("{not json")
    assert study.Clock.from_summary(tmp_path / "summary.json").s_per_step == study.DEFAULT_S_PER_STEP
    assert study.Clock.from_summary(tmp_path / "missing.json").episodes == 0


def test_is_done_counts_copied_checkpoints_only_once_copied(study, tmp_path):
    p = study.Protocol(out=tmp_path)
    swap = next(r for r in study.all_runs(1) if r.key == "sft_swap_s0")
    copy = study.Job("copy", swap, p.sft_steps, "views", study.CHECKPOINT_CONDITIONS)
    assert study.remaining(copy, p) == (0, 0) and not study.is_done(copy, p)  # no episodes of its own to count
    dst = study.eval_file(p, swap, p.sft_steps, "views")
    dst.parent.mkdir(parents=True)
    dst.write_text("")
    assert study.is_done(copy, p)
    assert not study.is_done(study.Job("train", swap), p)


def test_the_report_compares_each_later_seed_with_its_own_sft(study, tmp_path):
    p = study.Protocol(out=tmp_path, seeds=2)
    runs = {r.key: r for r in study.all_runs(2)}
    for key, wins in (("sft_s0", 10), ("sft_s1", 4), ("direct_at_s1", 10), ("direct_at_s0", 9)):
        rows = [
            {"suite": "libero_spatial", "task_id": 0, "init_state": 30 + i, "condition": "clean", "seed": i,
             "severity": None, "success": i < wins, "steps": 10, "wall_s": 1.0, "error": ""}
            for i in range(10)
        ]  # fmt: skip
        path = tmp_path / key / "eval" / "step=5000" / "views.jsonl"
        path.parent.mkdir(parents=True)
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = study.report(p, [runs[k] for k in ("sft_s0", "sft_s1", "direct_at_s0", "direct_at_s1")], progress={})
    main = pd.read_csv(tmp_path / "report" / "pvalues.csv", index_col="run")
    assert main.loc["direct_at_s1", "Original"] == pytest.approx(1.0)  # 10 vs sft_s0's 10: nothing to tell apart
    own = pd.read_csv(tmp_path / "report" / "seed1" / "pvalues.csv", index_col="run")
    assert list(own.index) == ["direct_at_s1"] and own.loc["direct_at_s1", "Original"] == pytest.approx(2 * 0.5**6)
    assert "seed1/pvalues.csv" in summary["report"] and not (tmp_path / "report" / "seed1" / "curves.png").exists()
    # over seeds, each against its own SFT: -10 pp (9 vs 10) and +60 pp (10 vs 4)
    seeds = pd.read_csv(tmp_path / "report" / "seeds.csv", index_col=["method", "cell"])
    assert list(seeds.index) == [("direct_at", "Original")]
    assert seeds.loc[("direct_at", "Original"), "mean"] == pytest.approx(25.0)
    assert seeds.loc[("direct_at", "Original"), "per_run"] == "direct_at_s0 -10.0, direct_at_s1 +60.0"
