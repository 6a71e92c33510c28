"""Acceptance of the recipes issue: `vrob-report` builds a paper-style table from two real short runs.

Two runs of the recipe (SFT and Fast-AT) on a small drawn dataset with the small CNN backbone, each
evaluated in real LIBERO rollouts (task 0 of two suites, shortened episodes) under clean, two shift axes and both
black-outs.
"""

import csv
from pathlib import Path

import pytest

from lightning_vrob.metrics import EvalSummary
from lightning_vrob.recipe import (
    DataConfig,
    FastATConfig,
    ModelConfig,
    ProbeConfig,
    RolloutConfig,
    TrainConfig,
    ViewSwapConfig,
    run,
)
from lightning_vrob.report import main as report_main

CONDITIONS = ["clean", "camera", "noise", "blackout_third", "blackout_wrist"]


def _run(tmp_path, name: str, at: bool) -> dict:
    return run(
        DataConfig(
            source="synthetic",
            episodes_per_task=4,
            frame_size=32,
            cache_dir=str(tmp_path / "data"),
            batch_size=4,
            num_workers=0,
            val_fraction=0.25,
        ),
        ModelConfig(backbone="cnn", image_size=32, hidden_size=32, head_mlp_dim=32, warmup_steps=0),
        TrainConfig(
            max_steps=2,
            effective_batch_size=None,
            precision="32-true",
            accelerator="cpu",
            devices=1,
            output_dir=str(tmp_path / "runs"),
            run_name=name,
            val_every_n_steps=2,
            checkpoint_every_n_steps=2,
            limit_val_batches=1,
            log_every_n_steps=1,
        ),
        FastATConfig(enabled=at, eps=4 / 255, ramp_steps=0),
        ViewSwapConfig(),
        ProbeConfig(draws=1, per_draw=4, batch_size=4),
        RolloutConfig(
            enabled=True,
            suites=["libero_spatial", "libero_object"],  # two: the report pools a cell over suites as the callback does
            tasks=[0],
            init_states=[0],
            conditions=CONDITIONS,
            num_workers=1,
            frame_size=64,
            video_episodes=0,
            max_episode_steps=16,
            instruction_check="warn",  # toy instructions, LIBERO tasks: a pipeline check, knowingly
        ),
    )


@pytest.mark.sim
@pytest.mark.slow
def test_report_table_from_two_short_runs(tmp_path):
    runs = [_run(tmp_path, "sft", at=False), _run(tmp_path, "direct_at", at=True)]
    for r, at in zip(runs, (False, True), strict=True):
        header = open(r["metrics_csv"]).readline()
        assert "val/rollout/clean/success" in header and "val/probe/grad_share_third" in header
        # Fast-AT logs its budget; the SFT run has no adversarial step to log
        assert ("train/at/eps" in header) == at, (r["run_dir"], header)
    out = tmp_path / "report"
    assert report_main([r["run_dir"] for r in runs] + ["--baseline", "sft", "--out", str(out)]) == 0
    for f in ("table.md", "reliance_map.png", "curves.png", "maps/sft.png", "maps/direct_at.png"):
        assert (out / f).read_bytes()[:4] in (b"\x89PNG", b"## S"), f
    rows = {row["run"]: row for row in csv.DictReader(open(out / "table.csv"))}
    assert set(rows) == {"sft", "direct_at"}
    for r in runs:
        # the report counts as the callback logged: same rates (in %), n and Wilson interval per condition
        text = max(Path(r["run_dir"]).glob("csv/closed_loop/*/summary.json")).read_text()
        summary = EvalSummary.from_json(text)
        assert summary.to_json() == text  # the file reads back as the callback's summary
        row = rows[Path(r["run_dir"]).name]
        for col, cond in (("Original", "clean"), ("Camera", "camera"), ("Noise", "noise")):
            st = summary.stats[cond]
            assert float(row[col]) == pytest.approx(100 * st.rate), (col, row)
            assert int(row[f"n_{col}"]) == st.completed > 0
            assert float(row[f"lo_{col}"]) == pytest.approx(100 * st.lo)
            assert float(row[f"hi_{col}"]) == pytest.approx(100 * st.hi)
        assert row["Light"] in ("", "nan", "–")  # not evaluated: empty, not 0
    inter = {row["run"]: row for row in csv.DictReader(open(out / "interventions.csv"))}
    assert set(inter) == {"sft", "direct_at"} and all(r["regime"] for r in inter.values())
    assert {row["run"] for row in csv.DictReader(open(out / "pvalues.csv"))} == {"direct_at"}
    md = (out / "table.md").read_text()
    assert "Original" in md and "Total" in md and "direct_at" in md and f"n={rows['sft']['n_Original']}" in md
