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
