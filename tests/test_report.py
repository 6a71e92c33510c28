"""vrob-report: paper-style tables, deltas, reliance map and curves from fake run directories.

The fixture's numbers are hand-computed. Run ``sft`` (latest step 200) pools its cells over two suites:

=========  =============================  ==============
cell       episodes (successes)           rate (%)
=========  =============================  ==============
Original   clean: 4 (3)                   75.0
Camera     2 (1) + 8 (1) = 10 (2)         20.0 (mean of suites would be 31.25)
Robot      4 (2, one of them crashed)     25.0
Noise      2 (2)                          100.0
Total      camera+robot+noise: 16 (5)     31.25 (mean of the three axes would be 48.33)
=========  =============================  ==============

Run ``at`` has no ``global_step`` (one evaluation): clean 4/4, camera 9/10, robot 0/4, noise 2/2, layout 5/5,
so Total = 16/21 = 76.19; black-outs 4/4 (third) and 0/4 (wrist): wrist-dominant, collapse index 1.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from lightning_vrob.report import (
    TABLE_COLUMNS,
    delta_table,
    intervention_table,
    load_run,
    load_runs,
    main,
    metric_curve,
    plot_curves,
    plot_reliance_map,
    read_rollouts_jsonl,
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
    assert sft["Robot"] == pytest.approx(25.0)  # the crashed "success" counts as a failure
    assert sft["Noise"] == pytest.approx(100.0)
    assert sft["Total"] == pytest.approx(100 * 5 / 16)
    mean_of_axes = sft[["Camera", "Robot", "Noise"]].mean()
    assert mean_of_axes == pytest.approx(48.333, abs=1e-3) and abs(sft["Total"] - mean_of_axes) > 10
    assert sft[["Language", "Light", "Background", "Layout"]].isna().all()
    assert at["Original"] == 100.0 and at["Camera"] == pytest.approx(90.0) and at["Layout"] == 100.0
    assert at["Total"] == pytest.approx(100 * 16 / 21)
    assert t.attrs["step"] == {"sft": 200, "at": None}
    assert t.attrs["n"]["sft"]["Camera"] == 10 and t.attrs["n"]["sft"]["Total"] == 16
    assert t.attrs["n"]["sft"]["Original"] == 4  # the duplicate record is counted once
    assert t.attrs["crashed"]["sft"]["Robot"] == 1

    md = to_markdown(t)
    lines = md.splitlines()
    assert lines[0].split("|")[1].strip() == "run" and [c.strip() for c in lines[0].split("|")[2:-1]] == list(
        TABLE_COLUMNS
    )
    sft_row = [c.strip() for c in lines[2].split("|")[1:-1]]
    assert sft_row == ["sft", "75.0", "20.0", "25.0", "–", "–", "–", "100.0", "–", "31.3"]  # 31.25 rounds half up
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
    assert d.loc["at", "Robot"] == pytest.approx(-25.0)
    assert d.loc["at", "Noise"] == pytest.approx(0.0)
    assert pd.isna(d.loc["at", "Layout"])  # missing in the baseline
    assert d.loc["at", "Total"] == pytest.approx(100 * 16 / 21 - 100 * 5 / 16)
    md = to_markdown(d)
    assert "+25.0" in md and "-25.0" in md and "+70.0" in md and "Differences to 'sft'" in md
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
    for path in (plot_reliance_map(runs, tmp_path / "out" / "map.png"), plot_curves(runs, tmp_path / "c.png")):
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000
    with pytest.raises(ValueError, match="threshold: expected a fraction in"):
        plot_reliance_map(runs, tmp_path / "m.png", threshold=50)
    empty = plot_curves(runs, tmp_path / "none.png", metrics=["val/probe/unknown"])
    assert empty.read_bytes()[:8] == PNG_MAGIC


def test_main_writes_all_outputs(run_dirs: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "report"
    assert main([str(d) for d in run_dirs] + ["--baseline", "sft", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "## Success rates (%)" in stdout and "## Δ vs sft (pp)" in stdout and "torn last line" in stdout
    for name in ("table.md", "table.csv", "deltas.csv", "interventions.csv", "reliance_map.png", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    for name in ("reliance_map.png", "curves.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    csv = pd.read_csv(out / "table.csv", index_col="run")
    assert csv.loc["sft", "Total"] == pytest.approx(31.25) and csv.loc["sft", "n_Total"] == 16
    assert csv.loc["sft", "step"] == 200 and pd.isna(csv.loc["at", "step"])
    assert pd.read_csv(out / "deltas.csv", index_col="run").loc["at", "Camera"] == pytest.approx(70.0)
    assert (out / "table.md").read_text(encoding="utf-8").strip() == stdout.strip()

    assert main([str(run_dirs[0]), "--names", "SFT-init", "--suites", "libero_spatial", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert main([str(run_dirs[0]), "--suites", "libero_spatial", "--step", "200"]) == 0
    row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| sft"))
    assert [c.strip() for c in row.split("|")[1:-1]][:3] == ["sft", "50.0", "12.5"]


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
