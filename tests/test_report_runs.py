"""Acceptance of the recipes issue: `vrob-report` builds a paper-style table from two real short runs.

Two runs of the recipe (SFT and Fast-AT) on a small drawn dataset with the small CNN backbone, each
evaluated in real LIBERO rollouts (shortened episodes) under clean, two shift axes and both black-outs.
"""

import csv

import pytest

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
            tasks=[0],
            init_states=[0],
            conditions=CONDITIONS,
            num_workers=1,
            frame_size=64,
            video_episodes=0,
            max_episode_steps=16,
        ),
    )


@pytest.mark.sim
@pytest.mark.slow
def test_report_table_from_two_short_runs(tmp_path):
    runs = [_run(tmp_path, "sft", at=False), _run(tmp_path, "direct_at", at=True)]
    for r in runs:
        header = open(r["metrics_csv"]).readline()
        assert "val/rollout/clean/success" in header and "val/probe/grad_share_third" in header
        assert "train/at/eps" in header or r["run_dir"].endswith("sft")
    out = tmp_path / "report"
    assert report_main([r["run_dir"] for r in runs] + ["--baseline", "sft", "--out", str(out)]) == 0
    for f in ("table.md", "table.csv", "reliance_map.png", "curves.png"):
        assert (out / f).stat().st_size > 0, f
    rows = {row["run"]: row for row in csv.DictReader(open(out / "table.csv"))}
    assert set(rows) == {"sft", "direct_at"}
    for row in rows.values():
        # one rollout per cell here; success is a percentage, the missing axes stay empty
        assert float(row["Original"]) in (0.0, 100.0)
        assert float(row["Camera"]) in (0.0, 100.0) and float(row["Noise"]) in (0.0, 100.0)
        assert row["Light"] in ("", "nan", "–")
    md = (out / "table.md").read_text()
    assert "Original" in md and "Total" in md and "direct_at" in md
