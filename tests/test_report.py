"""vrob-report: paper-style tables, deltas, reliance map and curves from fake run directories.

The fixture's numbers are hand-computed. Run ``sft`` (latest step 200) pools its cells over two suites:

=========  =============================  ==============
cell       episodes (successes)           rate (%)
=========  =============================  ==============
Original   clean: 4 (3)                   75.0
Camera     2 (1) + 8 (1) = 10 (2)         20.0 (mean of suites would be 31.25)
Robot      4 (2, one of them crashed)     33.3 (1 of the 3 completed: a crashed episode has no outcome)
Noise      2 (2)                          100.0
Total      camera+robot+noise: 15 (5)     33.33 (mean of the three axes would be 51.11)
=========  =============================  ==============

Run ``at`` has no ``global_step`` (one evaluation): clean 4/4, camera 9/10, robot 0/4, noise 2/2, layout 5/5,
so Total = 16/21 = 76.19; black-outs 4/4 (third) and 0/4 (wrist): wrist-dominant, collapse index 1.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from lightning_vrob.plots import plot_curves, plot_reliance_map
from lightning_vrob.report import (
    TABLE_COLUMNS,
    delta_table,
    histories,
    intervention_table,
    load_run,
    load_runs,
    main,
    metric_curve,
    read_rollouts_jsonl,
    reliance_inputs,
    success_table,
    to_markdown,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _episodes(
    suite: str,
    condition: str,
    successes: list[bool],
    *,
    step: int | None,
    errors: dict[int, str] | None = None,
    task_id: int = 0,
    seed0: int = 0,
) -> list[dict]:
    out = []
    for i, s in enumerate(successes):
        rec = {
            "suite": suite,
            "task_id": task_id,
            "init_state": i,
            "condition": condition,
            "seed": seed0 + i,
            "success": s,
            "steps": 120 if s else 300,
            "wall_s": 1.5,
            "error": (errors or {}).get(i),
        }
        if step is not None:
            rec["global_step"] = step
        out.append(rec)
    return out


def _write_jsonl(path: Path, records: list[dict], torn: str | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r) + "\n" for r in records)
    path.write_text(text + (torn or ""), encoding="utf-8")


def _make_sft(root: Path) -> Path:
    run = root / "sft"
    a, b = "libero_object", "libero_spatial"
    step100 = _episodes(a, "clean", [True, False], step=100)
    step200 = (
        _episodes(a, "clean", [True, True], step=200)
        + _episodes(b, "clean", [True, False], step=200)
        + _episodes(a, "camera", [True, False], step=200)
        + _episodes(b, "camera", [True] + [False] * 7, step=200)
        + _episodes(a, "robot", [True, False, False, True], step=200, errors={3: "MujocoException: unstable"})
        + _episodes(b, "noise", [True, True], step=200)
        + _episodes(a, "blackout_third", [False] * 4, step=200)
        + _episodes(a, "blackout_wrist", [False] * 4, step=200)
        + _episodes(a, "blur_third_6", [True, False], step=200)
        + _episodes(a, "blur_wrist_6", [False, False], step=200)
    )
    _write_jsonl(run / "eval" / "rollouts_step100.jsonl", step100)
    # torn last line: the evaluator was still writing
    _write_jsonl(run / "eval" / "rollouts_step200.jsonl", step200, torn='{"suite": "libero_object", "condit')
    # the same clean episode recorded again by a resumed evaluation, and a file that is not rollouts
    _write_jsonl(run / "eval" / "resumed" / "rollouts_step200.jsonl", step200[:1])
    _write_jsonl(run / "events.jsonl", [{"event": "start"}, {"event": "stop"}])
    logs = run / "lightning_logs"
    (logs / "version_2").mkdir(parents=True)
    (logs / "version_10").mkdir(parents=True)
    pd.DataFrame(
        {
            "step": [49, 99, 99, 199],
            "epoch": [0, 0, 0, 1],
            "train/loss": [0.9, 0.5, None, None],
            "val/view/collapse_index": [None, None, 0.1, 0.4],
            "val/probe/grad_share_third": [None, None, 0.45, 0.3],
            "val/probe/d_mean": [None, None, 0.002, -0.001],
            "val/rollout/clean/success": [None, None, 0.5, 0.7],
        }
    ).to_csv(logs / "version_2" / "metrics.csv", index=False)
    # a resumed logger (version_10 sorts after version_2) re-logged step 199: its value wins
    pd.DataFrame({"step": [199], "epoch": [1], "val/view/collapse_index": [0.0]}).to_csv(
        logs / "version_10" / "metrics.csv", index=False
    )
    return run


def _make_at(root: Path) -> Path:
    run = root / "at"
    o = "libero_object"
    recs = (
        _episodes(o, "clean", [True] * 4, step=None)
        + _episodes(o, "camera", [True] * 9 + [False], step=None)
        + _episodes(o, "robot", [False] * 4, step=None)
        + _episodes(o, "noise", [True, True], step=None)
        + _episodes(o, "layout", [True] * 5, step=None)
        + _episodes(o, "blackout_third", [True] * 4, step=None)
        + _episodes(o, "blackout_wrist", [False] * 4, step=None)
    )
    _write_jsonl(run / "rollouts.jsonl", recs)
    return run


@pytest.fixture
def run_dirs(tmp_path: Path) -> tuple[Path, Path]:
    return _make_sft(tmp_path / "runs"), _make_at(tmp_path / "runs")


def test_success_table_pools_over_suites_and_axes(run_dirs: tuple[Path, Path]) -> None:
    runs = load_runs(run_dirs)
    assert [r.name for r in runs] == ["sft", "at"]
    t = success_table(runs)
    assert list(t.columns) == list(TABLE_COLUMNS) and list(t.index) == ["sft", "at"]
    sft, at = t.loc["sft"], t.loc["at"]
    assert sft["Original"] == pytest.approx(75.0)
    assert sft["Camera"] == pytest.approx(20.0)  # pooled over suites, not (50 + 12.5) / 2
    # the crashed "success" has no outcome: left out of the rate (as the evaluation callback logs it), counted beside
    assert sft["Robot"] == pytest.approx(100 / 3)
    assert sft["Noise"] == pytest.approx(100.0)
    assert sft["Total"] == pytest.approx(100 * 5 / 15)
    mean_of_axes = sft[["Camera", "Robot", "Noise"]].mean()
    assert mean_of_axes == pytest.approx(51.111, abs=1e-3) and abs(sft["Total"] - mean_of_axes) > 10
    assert sft[["Language", "Light", "Background", "Layout"]].isna().all()
    assert at["Original"] == 100.0 and at["Camera"] == pytest.approx(90.0) and at["Layout"] == 100.0
    assert at["Total"] == pytest.approx(100 * 16 / 21)
    assert t.attrs["step"] == {"sft": 200, "at": None}
    assert t.attrs["n"]["sft"]["Camera"] == 10 and t.attrs["n"]["sft"]["Total"] == 15  # completed episodes
    assert t.attrs["episodes"]["sft"]["Total"] == 16 and t.attrs["episodes"]["sft"]["Robot"] == 4
    assert t.attrs["n"]["sft"]["Original"] == 4  # the duplicate record is counted once
    assert t.attrs["crashed"]["sft"]["Robot"] == 1
    # 95 % Wilson intervals (in %) beside every rate: 3 of 4 -> [30.06, 95.44], 5 of 15 -> [15.18, 58.29]
    assert t.attrs["lo"]["sft"]["Original"] == pytest.approx(30.06, abs=0.01)
    assert t.attrs["hi"]["sft"]["Original"] == pytest.approx(95.44, abs=0.01)
    assert (t.attrs["lo"]["sft"]["Total"], t.attrs["hi"]["sft"]["Total"]) == pytest.approx((15.18, 58.29), abs=0.01)
    assert t.attrs["n"]["sft"]["Light"] == 0 and pd.isna(t.attrs["lo"]["sft"]["Light"])

    md = to_markdown(t)
    lines = md.splitlines()
    assert lines[0].split("|")[1].strip() == "run" and [c.strip() for c in lines[0].split("|")[2:-1]] == list(
        TABLE_COLUMNS
    )
    sft_row = [c.strip() for c in lines[2].split("|")[1:-1]]
    assert sft_row == [
        "sft",
        "75.0 [30.1, 95.4] n=4",
        "20.0 [5.7, 51.0] n=10",
        "33.3 [6.1, 79.2] n=3",
        "–",
        "–",
        "–",
        "100.0 [34.2, 100.0] n=2",
        "–",
        "33.3 [15.2, 58.3] n=15",
    ]
    assert to_markdown(pd.DataFrame({"Total": [31.25]}), footnote="").splitlines()[2] == "| 0   |  31.3 |"  # half up
    plain = [c.strip() for c in to_markdown(t, intervals=False).splitlines()[2].split("|")[1:-1]]
    assert plain == ["sft", "75.0", "20.0", "33.3", "–", "–", "–", "100.0", "–", "33.3"]
    assert "sft (step 200): Original 4, Camera 10, Robot 4, Noise 2, Total 16 over 3/7 axes; 1 crashed" in md
    assert "at: Original 4, Camera 10, Robot 4, Noise 2, Layout 5, Total 21 over 4/7 axes" in md
    assert "not the mean of the axis rates" in md


def test_step_selection(run_dirs: tuple[Path, Path]) -> None:
    runs = load_runs(run_dirs)
    assert runs[0].steps == [100, 200] and runs[1].steps == []
    t = success_table(runs, step=100)
    assert t.loc["sft", "Original"] == pytest.approx(50.0) and pd.isna(t.loc["sft", "Camera"])
    assert t.loc["at", "Original"] == 100.0  # a run without global_step is one evaluation, used at any step
    with pytest.raises(
        ValueError, match=r"step: run 'sft' has no rollouts at global_step 300; its steps are \[100, 200\]"
    ):
        success_table(runs, step=300)


def test_delta_table(run_dirs: tuple[Path, Path]) -> None:
    t = success_table(load_runs(run_dirs))
    d = delta_table(t, "sft")
    assert list(d.index) == ["at"]
    assert d.loc["at", "Original"] == pytest.approx(25.0)
    assert d.loc["at", "Camera"] == pytest.approx(70.0)
    assert d.loc["at", "Robot"] == pytest.approx(-100 / 3)
    assert d.loc["at", "Noise"] == pytest.approx(0.0)
    assert pd.isna(d.loc["at", "Layout"])  # missing in the baseline
    assert d.loc["at", "Total"] == pytest.approx(100 * 16 / 21 - 100 * 5 / 15)
    md = to_markdown(d)
    assert "+25.0" in md and "-33.3" in md and "+70.0" in md and "Differences to 'sft'" in md
    with pytest.raises(ValueError, match=r"baseline: no run named 'nope'; the runs are \['sft', 'at'\]"):
        delta_table(t, "nope")


def test_intervention_table_and_regimes(run_dirs: tuple[Path, Path]) -> None:
    it = intervention_table(load_runs(run_dirs))
    assert list(it.columns) == [
        "clean",
        "blackout_third",
        "blackout_wrist",
        "blur_third_6",
        "blur_wrist_6",
        "collapse_index",
        "regime",
    ]
    assert it.loc["sft", "regime"] == "both_needed" and it.loc["sft", "collapse_index"] == 0.0
    assert it.loc["sft", "blur_third_6"] == 50.0 and it.loc["sft", "blur_wrist_6"] == 0.0
    assert it.loc["at", "regime"] == "wrist_dominant" and it.loc["at", "collapse_index"] == pytest.approx(1.0)
    assert pd.isna(it.loc["at", "blur_third_6"])
    assert "| at  |" in to_markdown(it) and "1.00" in to_markdown(it)


def test_torn_and_invalid_lines_are_tolerated(tmp_path: Path) -> None:
    good = _episodes("s", "clean", [True, False, True], step=5)
    path = tmp_path / "r.jsonl"
    lines = [json.dumps(good[0]), "{not json", json.dumps(good[1]), json.dumps({"other": 1}), json.dumps(good[2])]
    path.write_text("\n".join(lines) + "\n" + '{"suite": "s", "condition": "cle', encoding="utf-8")
    records, notes = read_rollouts_jsonl(path)
    assert [r["init_state"] for r in records] == [0, 1, 2]
    assert any("line 2: invalid JSON skipped" in n for n in notes)
    assert any("line 6: torn last line skipped" in n for n in notes)
    assert any("1 line(s) without 'condition'/'success' skipped" in n for n in notes)
    run = load_run(tmp_path)
    assert len(run.rollouts) == 3 and run.rollouts["success"].tolist() == [True, False, True]
    assert success_table([run]).loc[tmp_path.name, "Original"] == pytest.approx(200 / 3)


def test_nested_spec_records_and_duplicates(tmp_path: Path) -> None:
    spec = {"suite": "s", "task_id": 1, "init_state": 0, "condition": "camera", "seed": 7}
    recs = [
        {"spec": spec, "success": False, "error": None, "global_step": 10},
        {"spec": spec, "success": True, "error": None, "global_step": 10},  # re-recorded: the last one counts
        {"spec": {**spec, "seed": 8}, "success": True, "error": None, "global_step": 10},
    ]
    _write_jsonl(tmp_path / "x.jsonl", recs)
    run = load_run(tmp_path, name="nested")
    assert run.name == "nested" and len(run.rollouts) == 2 and run.rollouts["success"].all()
    assert any("1 duplicate episode record(s) counted once" in n for n in run.notes)
    assert len(load_run(tmp_path, dedupe=False).rollouts) == 3


def test_curves_from_csv_logs_and_rollouts(run_dirs: tuple[Path, Path]) -> None:
    sft = load_run(run_dirs[0])
    ci = metric_curve(sft, "val/view/collapse_index")
    assert ci.to_dict() == {99: 0.1, 199: 0.0}  # version_10 re-logged step 199 and wins over version_2
    assert metric_curve(sft, "val/rollout/clean/success").to_dict() == {99: 0.5, 199: 0.7}
    # not in the CSV log: pooled from the rollout files per global_step
    assert metric_curve(sft, "val/rollout/camera/success").to_dict() == {200: pytest.approx(0.2)}
    assert metric_curve(sft, "val/probe/unknown").empty


def test_plots_are_written(run_dirs: tuple[Path, Path], tmp_path: Path) -> None:
    runs = load_runs(run_dirs)
    rates, intervals = reliance_inputs(runs)
    assert rates["at"]["blackout_third"] == 1.0 and intervals["at"]["blackout_third"] == pytest.approx(
        (0.5101, 1.0), abs=1e-4
    )
    hist = histories(runs)
    assert [h["step"] for h in hist["sft"]] == [99, 100, 199, 200]  # CSV-logged diagnostics and rollout steps
    e200 = hist["sft"][-1]
    assert e200["rates"]["val/rollout/camera/success"] == pytest.approx(0.2)
    assert e200["intervals"]["val/rollout/camera/success"] == pytest.approx((0.0567, 0.5098), abs=1e-4)
    assert e200["collapse_index"] == 0.0 and "val/probe/grad_share_third" in hist["sft"][0]["rates"]
    for path in (
        plot_reliance_map(rates, tmp_path / "out" / "map.png", intervals=intervals),
        plot_reliance_map(rates["sft"], tmp_path / "sft.png", intervals=intervals["sft"], title="sft"),
        plot_curves(hist, tmp_path / "c.png"),
    ):
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000
    with pytest.raises(ValueError, match="threshold: expected a fraction in"):
        plot_reliance_map(rates, tmp_path / "m.png", threshold=50)
    with pytest.raises(ValueError, match=r"regime: expected one of .* got 'collapsed' for 'at'"):
        plot_reliance_map(rates, tmp_path / "m.png", regime={"at": "collapsed"})
    empty = plot_curves(hist, tmp_path / "none.png", keys=["val/probe/unknown"])
    assert empty.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match=r"history\['sft'\]\[0\]: expected keys 'step' and 'rates'"):
        plot_curves({"sft": [{"step": 1}]}, tmp_path / "x.png")


def test_main_writes_all_outputs(run_dirs: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "report"
    assert main([str(d) for d in run_dirs] + ["--baseline", "sft", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "## Success rates (%)" in stdout and "## Δ vs sft (pp)" in stdout and "torn last line" in stdout
    for name in ("table.md", "table.csv", "deltas.csv", "interventions.csv", "reliance_map.png", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    for name in ("reliance_map.png", "curves.png", "success_profile.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    csv = pd.read_csv(out / "table.csv", index_col="run")
    assert csv.loc["sft", "Total"] == pytest.approx(100 / 3) and csv.loc["sft", "n_Total"] == 15
    assert csv.loc["sft", "crashed_Robot"] == 1 and csv.loc["sft", "lo_Original"] == pytest.approx(30.06, abs=0.01)
    assert csv.loc["sft", "step"] == 200 and pd.isna(csv.loc["at", "step"])
    assert pd.read_csv(out / "deltas.csv", index_col="run").loc["at", "Camera"] == pytest.approx(70.0)
    assert (out / "table.md").read_text(encoding="utf-8").strip() == stdout.strip()

    assert main([str(run_dirs[0]), "--names", "SFT-init", "--suites", "libero_spatial", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert main([str(run_dirs[0]), "--suites", "libero_spatial", "--step", "200"]) == 0
    row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| sft"))
    assert [c.strip() for c in row.split("|")[1:-1]][:3] == ["sft", "50.0 [9.5, 90.5] n=2", "12.5 [2.2, 47.1] n=8"]


def test_cli_errors_name_the_problem(run_dirs: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    missing = tmp_path / "no_such_run"
    with pytest.raises(FileNotFoundError, match="no_such_run"):
        load_run(missing)
    with pytest.raises(SystemExit) as exc:
        main([str(run_dirs[0]), str(missing)])
    assert exc.value.code == 2 and "no_such_run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(d) for d in run_dirs] + ["--baseline", "direct_at"])
    assert "--baseline: no run named 'direct_at'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(run_dirs[0]), "--names", "a", "b"])
    assert "names: expected 1 names" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no rollout \\*.jsonl file and no metrics.csv found under .*empty"):
        load_run(tmp_path / "empty")
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0 and "--baseline NAME" in capsys.readouterr().out


def test_default_names_are_made_unique(tmp_path: Path) -> None:
    a = _make_at(tmp_path / "seed0")
    b = _make_at(tmp_path / "seed1")
    assert [r.name for r in load_runs([a, b])] == ["seed0/at", "seed1/at"]


def test_to_markdown_formatting() -> None:
    df = pd.DataFrame({"Total": [62.75, float("nan")], "regime": ["a|b", ""]}, index=["SFT", "AT"])
    md = to_markdown(df, footnote="")
    assert md.splitlines() == [
        "| run | Total | regime |",
        "|:----|------:|:-------|",
        "| SFT |  62.8 | a\\|b   |",
        "| AT  |     – | –      |",
    ]
    assert "+62.75" in to_markdown(df, digits=2, signed=True, footnote="")


def test_global_step_from_closed_loop_folders_and_mixed_records(tmp_path: Path) -> None:
    run = tmp_path / "cl"
    _write_jsonl(
        run / "closed_loop" / "epoch=0-step=50" / "episodes.jsonl", _episodes("s", "clean", [False, True], step=None)
    )
    _write_jsonl(
        run / "closed_loop" / "epoch=1-step=100" / "episodes.jsonl", _episodes("s", "clean", [True, True], step=None)
    )
    _write_jsonl(run / "extra.jsonl", _episodes("s", "clean", [False], step=None, seed0=9))  # no step anywhere
    data = load_run(run)
    assert data.steps == [50, 100]
    assert any("global_step 50 of 2 episode(s) read from the folder name" in n for n in data.notes)
    assert any("1 episode(s) without global_step are left out" in n for n in data.notes)
    t = success_table([data])
    assert t.loc["cl", "Original"] == 100.0 and t.attrs["n"]["cl"]["Original"] == 2
    assert success_table([data], step=50).loc["cl", "Original"] == 50.0
    assert metric_curve(data, "val/rollout/clean/success").to_dict() == {50: 0.5, 100: 1.0}


# --------------------------------------------------------------------------- closed-loop folders of a study
# Files as ClosedLoopEvalCallback._write leaves them: <run>/csv/closed_loop/epoch=E-step=S/{episodes.jsonl,
# summary.json} (records without global_step), <run>/csv/metrics.csv (a validation after step S logs at S - 1),
# <run>/config.json. One plan for every run: 20 episodes per condition (2 tasks x 10 init states), the first k in
# plan order succeed, so two runs' discordant episodes all go one way and McNemar's p is 2 * 0.5**|k_a - k_b|.
STUDY = {  # run: (AT views, {step: {condition: successes of 20}})
    "sft": ("none", {0: {"clean": 0, "blackout_third": 0, "blackout_wrist": 0},
                     100: {"clean": 10, "blackout_third": 0, "blackout_wrist": 0},
                     300: {"clean": 16, "blackout_third": 2, "blackout_wrist": 3, "gray_third": 12, "gray_wrist": 9,
                           "blur_third_6": 15, "blur_wrist_6": 16, "camera": 5, "noise": 10}}),
    "direct_at": ("both", {100: {"clean": 8, "blackout_third": 6, "blackout_wrist": 0},
                           300: {"clean": 18, "blackout_third": 17, "blackout_wrist": 0, "gray_third": 18,
                                 "gray_wrist": 1, "blur_third_6": 18, "blur_wrist_6": 10, "camera": 15, "noise": 18}}),
    "third_at": ("third", {100: {"clean": 10, "blackout_third": 9, "blackout_wrist": 0},
                           300: {"clean": 18, "blackout_third": 17, "blackout_wrist": 0}}),
    "wrist_at": ("wrist", {100: {"clean": 5, "blackout_third": 0, "blackout_wrist": 5},
                           300: {"clean": 10, "blackout_third": 0, "blackout_wrist": 9}}),
}  # fmt: skip


def _reliance(c: dict[str, int]) -> float:
    return (c["blackout_wrist"] - c["blackout_third"]) / c["clean"]


def _write_study(root: Path) -> dict[str, Path]:
    dirs = {}
    for run, (views, steps) in STUDY.items():
        base = root / run
        (base / "csv").mkdir(parents=True)
        (base / "config.json").write_text(json.dumps({"at": {"enabled": views != "none", "views": views}}))
        rows = []
        for k, (step, conds) in enumerate(steps.items()):
            recs, counts = [], {}
            for cond, wins in conds.items():
                for i in range(20):
                    spec = {"suite": "libero_spatial", "task_id": i // 10, "init_state": 30 + i % 10,
                            "condition": cond, "seed": 1000 + i, "severity": None}  # fmt: skip
                    ok = i < wins
                    recs.append({**spec, "success": ok, "steps": 50, "wall_s": 0.1, "error": "", "crashed": False})
                counts[f"{cond}/libero_spatial"] = {"successes": float(wins), "episodes": 20.0, "crashed": 0.0}
            for j, r in enumerate(recs):
                r["plan_index"] = j
            folder = base / "csv" / "closed_loop" / f"epoch={k}-step={step}"
            _write_jsonl(folder / "episodes.jsonl", recs)
            rates = {c: w / 20 for c, w in conds.items()}
            (folder / "summary.json").write_text(
                json.dumps({"step": step, "epoch": k, "rates": rates, "counts": counts})
            )
            if step > 0:
                rel = _reliance(conds)
                probe = {"val/probe/grad_share_third": 0.5 + 0.4 * rel, "val/probe/d_mean": -rel / 100}
                if run in ("sft", "wrist_at"):
                    probe["val/probe/blackout_share_third"] = 0.5 + 0.2 * rel
                rows += [{"step": step - 2, "train/loss": 0.5}, {"step": step - 1, **probe}]
        pd.DataFrame(rows).to_csv(base / "csv" / "metrics.csv", index=False)
        dirs[run] = base
    return dirs


@pytest.fixture
def study(tmp_path: Path) -> list:
    dirs = _write_study(tmp_path / "study")
    return load_runs(list(dirs.values()))


def test_closed_loop_folders_and_summary_json(study: list) -> None:
    sft = study[0]
    assert sft.name == "sft" and sft.steps == [0, 100, 300] and sft.at_views == "none"
    assert not any("global_step" in n for n in sft.notes)  # the callback's summary.json names the step
    assert study[1].at_views == "both" and len(sft.rollouts) == 60 + 60 + 180
    assert sft.metric_at("val/probe/grad_share_third", 100) == pytest.approx(0.5)  # logged at step 99
    assert math.isnan(sft.metric_at("val/probe/grad_share_third", 0)) and math.isnan(sft.metric_at("nope", 100))
    # a summary.json whose counts disagree with the episode file (e.g. a file cut short) is noted
    folder = sft.path / "csv" / "closed_loop" / "epoch=1-step=100"
    lines = (folder / "episodes.jsonl").read_text().splitlines()
    (folder / "episodes.jsonl").write_text("\n".join(lines[:-5]) + "\n")
    assert any("55 episode record(s), but summary.json counts 60" in n for n in load_run(sft.path).notes)
    # summary.json's step wins over the folder name
    other = folder.parent / "eval_b"
    _write_jsonl(other / "episodes.jsonl", [json.loads(ln) for ln in lines[:3]])
    (other / "summary.json").write_text(json.dumps({"step": 123}))
    assert 123 in load_run(sft.path).steps


def test_blackout_table_with_gray_intervals_and_collapse_interval(study: list) -> None:
    it = intervention_table(study, resamples=500)
    cols = ["clean", "blackout_third", "blackout_wrist", "gray_third", "gray_wrist", "blur_third_6", "blur_wrist_6"]
    assert list(it.columns) == [*cols, "collapse_index", "regime", "regime_gray"]  # the regime under gray too
    at = it.loc["direct_at"]
    # sft: 60 and 45 of clean 80 both >= half: either view suffices when the other is gray, not when it is black
    assert it.loc["sft", "regime_gray"] == "either_sufficient" and at["regime_gray"] == "wrist_dominant"
    assert it.loc["third_at", "regime_gray"] == ""  # no gray rollouts
    assert at["blackout_third"] == 85.0 and at["gray_wrist"] == 5.0 and at["regime"] == "wrist_dominant"
    assert at["collapse_index"] == pytest.approx(17 / 18)
    lo, hi = it.attrs["lo"]["direct_at"]["collapse_index"], it.attrs["hi"]["direct_at"]["collapse_index"]
    assert 0.7 < lo < 17 / 18 <= hi <= 1.0 and it.attrs["n"]["direct_at"]["collapse_index"] == 20
    assert it.attrs["lo"]["sft"]["gray_third"] == pytest.approx(38.66, abs=0.01)  # Wilson of 12 / 20
    assert pd.isna(it.loc["third_at", "gray_third"]) and it.loc["wrist_at", "regime"] == "third_dominant"
    assert it.loc["sft", "regime"] == "both_needed"
    md = to_markdown(it)
    assert "| direct_at |" in md and "0.94 [" in md and "gray = the view replaced by its mean colour" in md


def test_paired_mcnemar_against_the_baseline(study: list) -> None:
    from lightning_vrob.report import mcnemar_table

    p = mcnemar_table(study, "sft")
    assert list(p.index) == ["direct_at", "third_at", "wrist_at"]
    # clean: direct_at solved episodes 16, 17 that sft failed, nothing the other way: p = 2 * 0.5**2
    assert p.loc["direct_at", "Original"] == pytest.approx(0.5)
    # Total pools camera (10 discordant) and noise (8): p = 2 * 0.5**18
    assert p.loc["direct_at", "Total"] == pytest.approx(2 * 0.5**18)
    assert p.attrs["n"]["direct_at"]["Total"] == 40 and p.attrs["b10"]["direct_at"]["Total"] == 18
    assert p.attrs["b01"]["wrist_at"]["Original"] == 6 and p.loc["wrist_at", "Original"] == pytest.approx(2 * 0.5**6)
    assert pd.isna(p.loc["third_at", "Camera"]) and p.attrs["n"]["third_at"]["Camera"] == 0  # not evaluated
    q = mcnemar_table(study, "sft", columns=["blackout_wrist"])
    assert q.loc["wrist_at", "blackout_wrist"] == pytest.approx(2 * 0.5**6)
    assert "<0.001 n=40" in to_markdown(p) and "Exact McNemar test" in to_markdown(p)
    with pytest.raises(ValueError, match=r"baseline: no run named 'SFT'"):
        mcnemar_table(study, "SFT")
    df = study[1].rollouts.copy()  # a crashed episode has no outcome to pair
    df.loc[df.index[(df["condition"] == "clean") & (df["global_step"] == 300)][0], ["success", "crashed"]] = [
        False,
        True,
    ]
    study[1].rollouts = df
    assert mcnemar_table(study, "sft").attrs["n"]["direct_at"]["Original"] == 19


def test_total_with_start_states_as_the_unit(study: list, tmp_path: Path) -> None:
    from lightning_vrob.report import clustered_table, write_report

    t = clustered_table(study, "sft")
    assert list(t.index) == [("direct_at", "Total"), ("third_at", "Total"), ("wrist_at", "Total")]
    row = t.loc[("direct_at", "Total")]
    # camera: start states 5-14 direct_at-only, noise: 10-17; per start state d = 0 x5, 1 x5, 2 x5, 1 x3, 0 x2:
    # 13 start states differ, all one way, so the exact sign-flip p is 2 * 0.5**13, not McNemar's 2 * 0.5**18
    assert row["diff"] == pytest.approx(100 * 18 / 40) and row["clusters"] == 20 and row["n"] == 40
    assert row["p_value"] == pytest.approx(2 * 0.5**13)
    lo, hi = t.attrs["lo"][("direct_at", "Total")]["diff"], t.attrs["hi"][("direct_at", "Total")]["diff"]
    assert 0 < lo < 45 < hi <= 100
    assert t.loc[("third_at", "Total"), "n"] == 0 and pd.isna(t.loc[("third_at", "Total"), "p_value"])
    md = to_markdown(t)
    assert "| direct_at | Total |" in md and "start state (suite, task, init state) as the unit" in md
    written = write_report(study, tmp_path / "rep", baseline="sft", plots=False, resamples=200)
    csv = pd.read_csv(written["clustered.csv"])
    assert list(csv.columns) == ["run", "cell", "step", "diff", "p_value", "clusters", "n", "lo_diff", "hi_diff"]
    assert csv.loc[0, "step"] == 300 and "## Total vs sft, start states as the unit" in written["table.md"].read_text()


def test_a_method_against_its_own_seeds_baseline(study: list, tmp_path: Path) -> None:
    from lightning_vrob.metrics import across_seeds_test
    from lightning_vrob.report import across_seeds_table, write_report

    # two "seeds" of a method, each against its own baseline: direct_at vs sft and third_at vs wrist_at
    groups = {"at": [("direct_at", "sft"), ("third_at", "wrist_at")]}
    t = across_seeds_table(study, groups, columns={"Original": ["clean"], "Camera": ["camera"]})
    assert list(t.index) == [("at", "Original"), ("at", "Camera")]
    row = t.loc[("at", "Original")]  # clean at step 300: 18 vs 16 (+10 pp), 18 vs 10 (+40 pp)
    assert (row["seeds"], row["up"], row["down"], row["n"]) == (2, 2, 0, 40)
    assert row["mean"] == pytest.approx(25.0) and row["per_run"] == "direct_at +10.0, third_at +40.0"
    assert row["p_seeds"] == pytest.approx(across_seeds_test([0.1, 0.4])["p_value"])
    # pooled: 2 + 8 discordant episodes, all one way, each (pair, start state) its own cluster: 2 * 0.5**10;
    # merging the two pairs' start states (16 and 17 differ in both) would give 8 clusters, 2 * 0.5**8
    assert row["pooled"] == pytest.approx(25.0) and row["p_pooled"] == pytest.approx(2 * 0.5**10)
    lo, hi = t.attrs["lo"][("at", "Original")], t.attrs["hi"][("at", "Original")]
    assert lo["mean"] == -100.0 and hi["mean"] == 100.0  # t(1) = 12.7: the interval of 2 seeds, clipped
    assert 0 < lo["pooled"] < 25 < hi["pooled"]
    cam = t.loc[("at", "Camera")]  # only the first pair ran the camera axis: one seed, nothing over seeds
    assert cam["seeds"] == 1 and cam["mean"] == pytest.approx(50.0) and pd.isna(cam["p_seeds"])
    assert t.attrs["step"][("at", "Camera")] == 300
    md = to_markdown(t)
    assert "| at     | Original |" in md and "+25.0 [-100.0, 100.0]" in md and "at: direct_at vs sft" in md
    cam_cells = [c.strip() for c in md.splitlines()[3].split("|")[1:-1]]
    assert cam_cells[:7] == ["at", "Camera", "1", "1", "0", "+50.0", "–"]  # counts unsigned, no interval
    for bad, msg in [
        ({}, r"groups: expected at least one method"),
        ({"at": []}, r"groups\['at'\]: expected at least one \(run, baseline\) pair"),
        ({"at": [("direct_at", "SFT")]}, r"groups\['at'\]: no run named 'SFT'; the runs are \['sft'"),
        ({"at": [("sft", "sft")]}, r"groups\['at'\]: run 'sft' is paired with itself"),
        ({"at": [("direct_at", "sft"), ("direct_at", "wrist_at")]}, r"a run appears twice"),
        ({"at": ["direct_at"]}, r"expected \(run, baseline\) pairs, got 'direct_at'"),
    ]:
        with pytest.raises(ValueError, match=msg):
            across_seeds_table(study, bad)
    written = write_report(study, tmp_path / "rep", plots=False, resamples=200, across_seeds=groups)
    csv = pd.read_csv(written["seeds.csv"])
    assert list(csv.columns[:3]) == ["method", "cell", "step"]
    assert list(csv["cell"]) == ["Original", "Camera", "Noise", "Total"]  # the Table-1 columns either pair ran
    assert {"lo_mean", "hi_mean", "lo_pooled", "hi_pooled", "per_run"} <= set(csv.columns)
    assert "## Over training seeds, each run vs its own seed's baseline" in written["table.md"].read_text()
    assert "seeds.csv" not in write_report(study, tmp_path / "rep2", plots=False, resamples=200)


def test_attack_placement_table(study: list) -> None:
    from lightning_vrob.report import placement_table

    t = placement_table(study, resamples=200)
    assert list(t.columns) == ["clean", "blackout_wrist", "blackout_third", "collapse_index", "regime"]
    assert [k[:2] for k in t.index][:6:2] == [("third", "third_at"), ("wrist", "wrist_at"), ("both", "direct_at")]
    assert list(t.index)[-3:] == [("none", "sft", 0), ("none", "sft", 100), ("none", "sft", 300)]
    assert t.loc[("third", "third_at", 300), "blackout_third"] == 85.0
    assert t.loc[("wrist", "wrist_at", 300), "regime"] == "third_dominant"
    assert t.attrs["n"][("wrist", "wrist_at", 100)]["clean"] == 20
    tagged = placement_table(study, {"sft": "baseline"}, resamples=200)
    assert ("baseline", "sft", 300) in tagged.index
    md = to_markdown(t).splitlines()
    cells = [c.strip() for c in md[2].split("|")[1:-1]]
    assert md[0].startswith("| AT views | run") and cells[:4] == ["third", "third_at", "100", "50.0 [29.9, 70.1] n=20"]
    with pytest.raises(ValueError, match=r"at_views: no run named \['nope'\]"):
        placement_table(study, {"nope": "third"})


def test_probe_against_closed_loop_reliance(study: list, tmp_path: Path) -> None:
    from lightning_vrob.plots import plot_probe_scatter
    from lightning_vrob.report import probe_rollout_correlation, probe_rollout_points, spearman_interval

    pts = probe_rollout_points(study, resamples=200)
    assert len(pts) == 8 and pts.attrs["skipped"] == ["sft@0"]  # S(clean) = 0: reliance undefined
    row = pts[(pts["run"] == "sft") & (pts["step"] == 300)].iloc[0]
    assert row["reliance"] == pytest.approx(1 / 16) and row["n"] == 20
    assert row["reliance_lo"] <= row["reliance"] <= row["reliance_hi"]
    assert row["val/probe/grad_share_third"] == pytest.approx(0.5 + 0.4 / 16)
    corr = probe_rollout_correlation(pts)
    assert corr.loc["val/probe/grad_share_third", "rho"] == pytest.approx(1.0)
    assert corr.loc["val/probe/d_mean", "rho"] == pytest.approx(-1.0)
    assert corr.loc["val/probe/grad_share_third", "n"] == 8 and corr.loc["val/probe/blackout_share_third", "n"] == 4
    lo, hi = corr.loc["val/probe/grad_share_third", ["lo", "hi"]]
    assert 0.9 < lo < 1.0 and hi == pytest.approx(1.0)
    # scipy's Spearman (1 - 6 * 4 / (5 * 24) = 0.8), the Bonett-Wright Fisher-z interval checked by hand
    r = spearman_interval([1, 2, 3, 4, 5], [2, 1, 3, 5, 4])
    half = 1.959964 * math.sqrt((1 + 0.8**2 / 2) / 2)
    assert r["rho"] == pytest.approx(0.8) and r["n"] == 5
    assert (r["lo"], r["hi"]) == pytest.approx((math.tanh(math.atanh(0.8) - half), math.tanh(math.atanh(0.8) + half)))
    assert math.isnan(spearman_interval([1, 2, 3], [1, 1, 1])["rho"])  # no ranking on a constant side
    with pytest.raises(ValueError, match="x, y: expected sequences of equal length, got 3 and 2"):
        spearman_interval([1, 2, 3], [1, 2])
    png = plot_probe_scatter(pts.to_dict("records"), tmp_path / "s.png", correlations=corr.T.to_dict())
    assert png.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="points: expected at least one checkpoint with a finite 'reliance'"):
        plot_probe_scatter([{"run": "a", "step": 1, "reliance": 0.1}], tmp_path / "x.png", metrics=["val/probe/d_mean"])


def test_probe_against_graded_reliance(study: list, tmp_path: Path) -> None:
    from lightning_vrob.report import (
        GRADED_RELIANCE,
        build_tables,
        graded_probe_correlation,
        probe_rollout_correlation,
        probe_rollout_points,
        write_report,
    )

    assert GRADED_RELIANCE["reliance_blur_8"] == ("blur_wrist_8", "blur_third_8")
    assert GRADED_RELIANCE["reliance_swap"] == ("swap_wrist", "swap_third")
    pts = probe_rollout_points(study, resamples=200).set_index(["run", "step"])
    # gray and blur 6 at step 300 only: (S(x_wrist) - S(x_third)) / S(clean)
    assert pts.loc[("sft", 300), "reliance_gray"] == pytest.approx((9 - 12) / 16)
    assert pts.loc[("direct_at", 300), "reliance_blur_6"] == pytest.approx((10 - 18) / 18)
    assert pts[["reliance_gray", "reliance_blur_6"]].notna().sum().tolist() == [2, 2]
    assert pts["reliance_blur_8"].isna().all() and pts["reliance_swap"].isna().all()  # no substitution rollouts
    graded = graded_probe_correlation(pts.reset_index())
    assert set(graded.index.get_level_values("reliance")) == {"reliance_gray", "reliance_blur_6"}
    assert graded["n"].le(2).all() and graded["rho"].isna().all()  # <= two checkpoints: no ranking to report
    # four checkpoints whose blur-8 reliance falls as a probe value rises: rho = -1 over n = 4
    synth = pd.DataFrame({"run": list("abcd"), "step": 1, "reliance": 0.0, "reliance_blur_8": [0.4, 0.3, 0.2, -0.1],
                          "val/probe/grad_share_third": [0.1, 0.2, 0.3, 0.4]})  # fmt: skip
    one = graded_probe_correlation(synth)
    assert list(one.index) == [("reliance_blur_8", "val/probe/grad_share_third")]
    assert one.iloc[0]["rho"] == pytest.approx(-1.0) and one.iloc[0]["n"] == 4
    with pytest.raises(ValueError, match=r"reliance: expected 'reliance' or one of \['reliance_gray'"):
        probe_rollout_correlation(synth, reliance="clean")
    md = build_tables(study, resamples=200).markdown()
    assert "## Offline probe vs graded closed-loop reliance" in md and "| reliance_gray   |" in md
    written = write_report(study, tmp_path / "rep", plots=False, resamples=200)
    csv = pd.read_csv(written["probe_correlation_graded.csv"])
    assert list(csv.columns[:3]) == ["reliance", "metric", "rho"] and len(csv) == 6


def test_a_checkpoint_two_runs_share_counts_once(study: list, tmp_path: Path) -> None:
    from lightning_vrob.report import build_tables, probe_rollout_correlation, probe_rollout_points

    # an SFT->X run that starts from SFT's checkpoint holds SFT's evaluation of it: here every checkpoint
    shutil.copytree(study[0].path, tmp_path / "sft_copy")
    copy = load_run(tmp_path / "sft_copy")
    probe = [c for c in copy.metrics.columns if c.startswith("val/probe/")]
    copy.metrics[probe] = copy.metrics[probe].astype("float32").astype(float)  # logged in float32 there
    runs = [*study, copy]
    pts = probe_rollout_points(runs, resamples=200)
    assert len(pts) == 8 and pts.attrs["shared"] == ["sft_copy@100 = sft@100", "sft_copy@300 = sft@300"]
    assert probe_rollout_correlation(pts).loc["val/probe/grad_share_third", "n"] == 8
    md = build_tables(runs, resamples=200).markdown()
    assert "Counted once (one checkpoint, two runs): sft_copy@100 = sft@100, sft_copy@300 = sft@300." in md
    # a probe metric the run did not log leaves nothing to tell two checkpoints apart by: both stay
    assert len(probe_rollout_points(runs, ("val/probe/grad_share_third", "val/probe/nope"), resamples=200)) == 10
    copy.metrics[probe] = copy.metrics[probe] * 1.001  # another checkpoint with the same success counts
    assert len(probe_rollout_points(runs, resamples=200)) == 10


def test_cli_study_outputs(study: list, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rep"
    args = [str(r.path) for r in study] + ["--baseline", "sft", "--at-views", "sft=SFT", "--out", str(out)]
    seeds = ["--across-seeds", "at=direct_at:sft,third_at:wrist_at", "wrist=wrist_at:sft"]
    assert main([*args, "--resamples", "200", *seeds]) == 0
    stdout = capsys.readouterr().out
    heads = ("## Paired tests vs sft", "## View interventions", "## Attack placement", "## Offline probe vs")
    for head in (*heads, "## Over training seeds"):
        assert head in stdout, head
    assert "Left out (S(clean) = 0): sft@0" in stdout
    names = ["table.md", "table.csv", "pvalues.csv", "interventions.csv", "interventions_pvalues.csv", "placement.csv"]
    names += ["probe_rollout.csv", "probe_correlation.csv", "reliance_map.png", "curves.png", "probe_scatter.png"]
    names += ["clustered.csv", "seeds.csv", "success_profile.png", *(f"maps/{r}.png" for r in STUDY)]
    for name in names:
        assert (out / name).stat().st_size > 0, name
    table = pd.read_csv(out / "table.csv", index_col="run")
    assert table.loc["direct_at", "Camera"] == 75.0 and table.loc["direct_at", "n_Camera"] == 20
    assert table.loc["direct_at", "lo_Camera"] == pytest.approx(53.13, abs=0.01)
    pv = pd.read_csv(out / "pvalues.csv", index_col="run")
    assert pv.loc["direct_at", "Total"] == pytest.approx(2 * 0.5**18) and pv.loc["direct_at", "n_Total"] == 40
    place = pd.read_csv(out / "placement.csv")
    assert set(place["AT views"]) == {"SFT", "third", "wrist", "both"}
    by_seed = pd.read_csv(out / "seeds.csv", index_col=["method", "cell"])
    assert by_seed.loc[("at", "Original"), "mean"] == pytest.approx(25.0)
    assert by_seed.loc[("wrist", "Original"), "mean"] == pytest.approx(-30.0)  # 10 vs 16 of 20
    corr = pd.read_csv(out / "probe_correlation.csv", index_col="metric")
    assert corr.loc["val/probe/grad_share_third", "rho"] == pytest.approx(1.0)
    for bad, msg in (
        (["--at-views", "sft"], "--at-views: expected NAME=VIEWS"),
        (["--at-views", "nope=third"], r"--at-views: no run named \['nope'\]"),
        (["--resamples", "0"], "--resamples: expected a positive int"),
        (["--across-seeds", "at=direct_at"], r"--across-seeds: expected METHOD=RUN:BASELINE"),
        (["--across-seeds", "at=a:b", "at=c:d"], r"--across-seeds: method 'at' is given twice"),
        (["--across-seeds", "at=nope:sft"], r"--across-seeds: no run named \['nope'\]"),
    ):
        with pytest.raises(SystemExit):
            main([str(study[0].path), *bad])
        assert re.search(msg, capsys.readouterr().err), bad


def test_plots_with_many_runs_keep_runs_apart(tmp_path: Path) -> None:
    """A study has more runs than tab10 has colours: each run's series must stay distinguishable and the
    Table-1 figure bounded in size (it was 56 in wide for 16 runs before it was capped)."""
    from PIL import Image

    from lightning_vrob.plots import _series, plot_probe_scatter, plot_success_profile

    styles = [(tuple(s["color"]), s["marker"], s["ls"]) for s in map(_series, range(40))]
    assert len(set(styles)) == 40
    runs = [f"run{i}" for i in range(16)]
    cols = ["Original", "Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout", "Total"]
    rates = {r: {c: (i + j) % 10 / 10 for j, c in enumerate(cols)} for i, r in enumerate(runs)}
    png = plot_success_profile(rates, tmp_path / "p.png")
    w, h = Image.open(png).size
    assert w <= 2400 and h < 600  # 24 in at 100 dpi
    pts = [
        {
            "run": r,
            "step": 1000 * k,
            "reliance": -i / 16,
            "val/probe/grad_share_third": (i + k) / 20,
            "val/probe/d_mean": k / 10,
        }
        for i, r in enumerate(runs)
        for k in (1, 2)
    ]
    # one legend for all panels, below them, built from two panels that each hold every run
    png = plot_probe_scatter(pts, tmp_path / "s.png", metrics=["val/probe/grad_share_third", "val/probe/d_mean"])
    assert png.read_bytes()[:8] == PNG_MAGIC
