"""``recipes/side_by_side.py`` / :mod:`lightning_vrob.recipe.side_by_side`: arms of one preset trained side by side
in their own processes, resumed and skipped as their folders say, and one report over them."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from lightning_vrob.recipe import RecipeConfigError
from lightning_vrob.recipe.side_by_side import plan_arms, run_side_by_side

ROOT = Path(__file__).resolve().parents[1]
PRESET = ROOT / "recipes" / "configs" / "cpu_demo.yaml"


def _tiny(tmp_path: Path, steps: int) -> list[str]:
    """The testbed preset on tiny synthetic data, no rollouts (the real-simulator recipe runs elsewhere)."""
    return [
        "--data.source", "synthetic", "--data.episodes_per_task", "6", "--data.cache_dir", str(tmp_path / "cache"),
        "--train.max_steps", str(steps), "--train.val_every_n_steps", "2", "--train.checkpoint_every_n_steps", "2",
        "--rollout.enabled", "false", "--probe.per_draw", "4", "--train.log_every_n_steps", "1",
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("arms", "message"),
    [
        ({}, r"--arms: expected a mapping of at least one arm"),
        ({"a b": None}, r"--arms: arm name 'a b' is not a folder name"),
        ({"sft": {"attack": {"eps": 1}}}, r"--arms\.sft: unknown option group 'attack'"),
        ({"sft": {"at": 3}}, r"--arms\.sft\.at: expected a mapping of options, got 3"),
        ({"sft": {"train": {"run_name": "x"}}}, r"--arms\.sft\.train: \['run_name'\] are set by the launcher"),
        ({"sft": [1]}, r"--arms\.sft: expected a mapping of option groups"),
    ],
)
def test_a_bad_arm_is_named(arms, message):
    with pytest.raises(RecipeConfigError, match=message):
        plan_arms(arms)


def test_missing_files_and_parallel_are_named(tmp_path):
    with pytest.raises(RecipeConfigError, match=r"--preset: no such file"):
        run_side_by_side(tmp_path / "nope.yaml", {"sft": None}, out=tmp_path)
    with pytest.raises(RecipeConfigError, match=r"--recipe: no such file"):
        run_side_by_side(PRESET, {"sft": None}, recipe=tmp_path / "r.py", out=tmp_path)
    with pytest.raises(RecipeConfigError, match=r"--parallel: expected an int >= 1, got 0"):
        run_side_by_side(PRESET, {"sft": None}, parallel=0, out=tmp_path)


def test_prepare_data_makes_the_demos_and_no_run_folder(tmp_path, capsys):
    from jsonargparse import CLI

    spec = importlib.util.spec_from_file_location("_qwen_oft", ROOT / "recipes" / "qwen_oft.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # jsonargparse resolves the postponed annotations through sys.modules
    spec.loader.exec_module(mod)
    args = ["--config", str(PRESET), *_tiny(tmp_path, 2), "--train.output_dir", str(tmp_path / "runs")]
    out = CLI(mod.main, as_positional=False, args=[*args, "--prepare_data", "true"])
    assert out["prepare_data"] and all(Path(p).is_file() for p in out["paths"])
    assert not (tmp_path / "runs").exists()  # no run folder, no config.json, no training


def test_a_preparation_that_fails_starts_no_arm(tmp_path):
    with pytest.raises(RuntimeError, match=r"arm 'bad': preparing its demonstrations exited with code 1"):
        run_side_by_side(PRESET, {"bad": {"at": {"enabled": True, "eps": -1.0}}, "sft": None}, out=tmp_path / "cmp",
                         extra=_tiny(tmp_path, 2), report=False)  # fmt: skip
    assert not (tmp_path / "cmp" / "sft").exists() and not (tmp_path / "cmp" / "bad" / "config.json").exists()


@pytest.mark.slow
def test_two_arms_train_side_by_side_then_resume_and_skip(tmp_path):
    out = tmp_path / "cmp"
    arms = {"sft": None, "direct_at": {"at": {"enabled": True, "eps": 2 / 255, "ramp_steps": 2}}}
    first = run_side_by_side(PRESET, arms, out=out, extra=_tiny(tmp_path, 2), status_every_s=0.5)
    assert {a: r["state"] for a, r in first["arms"].items()} == {"sft": "fresh", "direct_at": "fresh"}
    assert all(r["returncode"] == 0 for r in first["arms"].values())
    assert json.loads((out / "direct_at" / "config.json").read_text())["at"]["enabled"] is True
    assert json.loads((out / "sft" / "config.json").read_text())["at"]["enabled"] is False
    assert first["report"]["baseline"] is None  # no rollouts: nothing to pair
    assert Path(first["report"]["files"]["curves.png"]).is_file()
    assert "train/at/adv_loss" in (out / "direct_at" / "csv" / "metrics.csv").read_text()

    # an arm killed after its checkpoint (no summary.json) resumes from last.ckpt; a finished arm is not trained
    (out / "sft" / "summary.json").unlink()
    done_ckpt = (out / "direct_at" / "checkpoints" / "last.ckpt").stat().st_mtime_ns
    second = run_side_by_side(PRESET, arms, out=out, extra=_tiny(tmp_path, 4), report=False)
    assert {a: r["state"] for a, r in second["arms"].items()} == {"sft": "resume", "direct_at": "done"}
    assert "--train.ckpt_path" in second["arms"]["sft"]["command"]
    assert (out / "sft" / "checkpoints" / "step000004.ckpt").is_file()
    assert not (out / "direct_at" / "checkpoints" / "step000004.ckpt").exists()
    assert (out / "direct_at" / "checkpoints" / "last.ckpt").stat().st_mtime_ns == done_ckpt
    calls = json.loads((out / "side_by_side.json").read_text())["calls"]
    assert [c["arms"]["sft"]["state"] for c in calls] == ["fresh", "resume"]  # the first call's times are kept

    # the script: same arms from a side-by-side file, nothing left to train; it prints each arm and the report
    cfg = tmp_path / "cmp.yaml"
    cfg.write_text(json.dumps({"preset": str(PRESET), "out": str(out), "arms": arms, "extra": _tiny(tmp_path, 4)}))
    script = [sys.executable, str(ROOT / "recipes" / "side_by_side.py"), "--config", str(cfg)]
    res = subprocess.run(script, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "sft: done" in res.stdout and "direct_at: done" in res.stdout and "curves:" in res.stdout


@pytest.mark.parametrize("comparison", sorted((ROOT / "recipes" / "comparisons").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_comparison_dry_runs_each_arm(comparison, tmp_path, capsys):
    import yaml
    from jsonargparse import CLI

    spec = yaml.safe_load(comparison.read_text())
    arms = plan_arms(spec["arms"])
    preset = ROOT / spec["preset"]
    assert preset.is_file() and len(arms) >= 2
    spec_ = importlib.util.spec_from_file_location("_qwen_oft_cmp", ROOT / "recipes" / "qwen_oft.py")
    mod = importlib.util.module_from_spec(spec_)
    sys.modules[spec_.name] = mod
    spec_.loader.exec_module(mod)
    for arm in arms:
        overlay = tmp_path / f"{arm.name}.yaml"
        overlay.write_text(json.dumps(dict(arm.overrides)))
        args = ["--config", str(preset), "--config", str(overlay), "--train.output_dir", str(tmp_path / "runs"),
                "--train.run_name", arm.name, "--dry_run", "true"]  # fmt: skip
        desc = CLI(mod.main, as_positional=False, args=args)
        assert desc["dry_run"] and desc["run_dir"].endswith(arm.name)
        names = [c["callback"] for c in desc["callbacks"]]
        assert ("FastATCallback" in names) == bool(arm.overrides.get("at", {}).get("enabled")), arm.name
    capsys.readouterr()
