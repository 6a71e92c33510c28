"""benchmarks/alarm_replay.py: the closed-loop side reads a regime under each chosen removal kind."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def replay():
    spec = importlib.util.spec_from_file_location("_vrob_alarm_replay", ROOT / "benchmarks" / "alarm_replay.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _write(run_dir: Path, step: int, part: str, counts: dict[str, int], n: int = 10) -> None:
    d = run_dir / "eval" / f"step={step}"
    d.mkdir(parents=True, exist_ok=True)
    rows = [
        {"suite": "libero_spatial", "condition": c, "init_state": i, "success": i < k, "error": ""}
        for c, k in counts.items()
        for i in range(n)
    ]
    (d / f"{part}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_substitution_family_marks_a_collapse_black_out_hides(replay, tmp_path):
    # A policy that ignores the third view's content (substituted: 9/10 as clean) yet fails on a black frame (0/10):
    # wrist-dominant only when the removal is in distribution.
    run = tmp_path / "direct_at_s0"
    _write(run, 2000, "views", {"clean": 10, "blackout_third": 0, "blackout_wrist": 0})
    _write(run, 5000, "views", {"clean": 10, "blackout_third": 0, "blackout_wrist": 0})
    _write(run, 5000, "removals", {"gray_third": 0, "gray_wrist": 0, "swap_third": 9, "swap_wrist": 0})

    default = replay.closed_loop(run)
    assert set(default[5000]) == {"rates", "blackout", "gray"}
    assert default[5000]["blackout"] == default[5000]["gray"] == "both_needed"
    assert replay.crossing(default) is None

    points = replay.closed_loop(run, ("blackout", "gray", "substitution"))
    assert points[2000]["substitution"] is None  # not rolled out there: no regime, not "both_needed"
    assert points[5000]["substitution"] == "wrist_dominant"
    assert points[5000]["rates"]["swap_third"] == [9, 10]
    cross = replay.crossing(points)
    assert cross is not None
    assert (cross["step"], cross["via"], cross["direction"], cross["window"]) == (
        5000,
        "substitution",
        "wrist",
        [0, 5000],
    )


def test_unknown_family_is_refused(replay, capsys):
    with pytest.raises(SystemExit):
        replay.main(["--families", "blur"])
    assert "--families" in capsys.readouterr().err


def _log(run_dir: Path, shares: list[tuple[float, float]]) -> None:
    """A run's ``csv/metrics.csv`` (one validation row per 1,000 steps), ``config.json`` and ``summary.json``."""
    (run_dir / "csv").mkdir(parents=True, exist_ok=True)
    lines = ["step,val/loss,val/probe/grad_share_third,val/probe/blackout_share_third"]
    lines += [f"{1000 * (i + 1) - 1},0.1,{g},{b}" for i, (g, b) in enumerate(shares)]
    (run_dir / "csv" / "metrics.csv").write_text("\n".join(lines) + "\n")
    (run_dir / "config.json").write_text(json.dumps({"train": {"init_from": None}}))
    (run_dir / "summary.json").write_text("{}")


def test_reference_setting_reads_bands_off_the_same_seeds_sft(replay, tmp_path):
    # SFT leans on the wrist (shares 0.2-0.3, below the fixed band's 0.2 edge once): the fixed band false-alarms on
    # it, its own bands (0.1, ...) do not; a run whose share falls to 0.05 fires under both
    study = tmp_path / "study"
    _log(study / "sft_s0", [(0.3, 0.25), (0.19, 0.2), (0.22, 0.21)])
    _log(study / "direct_at_s0", [(0.25, 0.3), (0.05, 0.2), (0.04, 0.2)])
    for run, third in (("sft_s0", 0), ("direct_at_s0", 9)):
        _write(study / run, 3000, "views", {"clean": 10, "blackout_third": third, "blackout_wrist": 0})
    out = replay.main(["--study", str(study), "--out", str(tmp_path / "out")])
    sft, at = out["runs"]["sft_s0"], out["runs"]["direct_at_s0"]
    assert sft["reference"] == at["reference"] == "sft_s0"
    assert at["reference_bands"]["val/probe/grad_share_third"] == pytest.approx((0.095, 0.65))
    assert sft["settings"]["patience1"]["class"] == "false_alarm"
    assert sft["settings"]["reference_p1"]["class"] == "correct_rejection"
    assert at["settings"]["reference_p1"]["class"] == "hit"
    assert at["settings"]["reference_p1"]["fired"][0] == {"step": 2000, "direction": "wrist"}
    assert "same seed's SFT x0.5" in (tmp_path / "out" / "table.md").read_text()

    (study / "sft_s0" / "csv" / "metrics.csv").unlink()
    with pytest.raises(ValueError, match="no same-seed SFT run"):
        replay.main(["--study", str(study), "--out", str(tmp_path / "out")])
