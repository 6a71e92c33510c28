"""Official LIBERO-Plus variants as evaluation episodes: specs, records, the callback's metrics, the report table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import lightning as L
import pytest
from torch.utils.data import DataLoader

from _toy import PooledLinearPolicy, PooledViewData
from lightning_vrob.callbacks import ClosedLoopEvalCallback
from lightning_vrob.conditions import OFFICIAL_CONDITIONS, is_official, parse_condition
from lightning_vrob.sim.liberoplus_eval import parse_task_ids
from lightning_vrob.sim.rollout import EpisodeResult, EpisodeSpec, check_train_overlap, episode_key

CAM = (
    "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate_view_0_0_100_2_352_initstate_0"
)
LAYOUT = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate_level1_sample1"


def test_official_conditions_are_their_own_kind() -> None:
    c = parse_condition("liberoplus_camera")
    assert c.is_official and not c.is_shift and c.axis == "camera" and parse_condition("camera").axis == "camera"
    assert len(OFFICIAL_CONDITIONS) == 7 and is_official("liberoplus_noise") and not is_official("noise")
    with pytest.raises(ValueError, match="'liberoplus_<axis>'"):
        parse_condition("liberoplus_weather")


def test_specs_name_their_variant_and_records_keep_the_old_layout() -> None:
    spec = EpisodeSpec("libero_spatial", 0, 0, "liberoplus_camera", variant=CAM)
    assert spec.key.endswith("/" + CAM) and episode_key(spec)[-1] == CAM and len(episode_key(spec)) == 7
    plain = EpisodeSpec("libero_spatial", 0, 30)
    assert len(episode_key(plain)) == 6 and plain.key == "libero_spatial/0/30/clean/-/0"  # keys of old plans hold
    with pytest.raises(ValueError, match="variant: expected a LIBERO-Plus task name"):
        EpisodeSpec("libero_spatial", 0, 0, "liberoplus_camera")
    with pytest.raises(ValueError, match="variant: expected None for condition 'camera'"):
        EpisodeSpec("libero_spatial", 0, 0, "camera", variant=CAM)
    res = EpisodeResult.failed(spec, "boom")
    assert res.variant == CAM and res.spec == spec and json.loads(res.to_json())["variant"] == CAM
    assert "variant" not in json.loads(EpisodeResult.failed(plain, "boom").to_json())
    assert EpisodeResult.from_dict(json.loads(res.to_json())).key == spec.key


def test_held_out_check_knows_which_variants_start_where() -> None:
    train = {("libero_spatial", 0, 0)}
    cam = EpisodeSpec("libero_spatial", 0, 0, "liberoplus_camera", variant=CAM)
    lay = EpisodeSpec("libero_spatial", 0, 0, "liberoplus_layout", variant=LAYOUT)
    with pytest.raises(ValueError, match="training episodes"):
        check_train_overlap([cam], train)  # a camera variant starts from its base task's init state 0
    assert check_train_overlap([lay], train) == []  # a layout variant from its own init-state file


def test_task_id_ranges() -> None:
    assert parse_task_ids("0-3,7") == [0, 1, 2, 3, 7] and parse_task_ids(None) is None and parse_task_ids("all") is None
    for bad in ("a", "3-1", "1-x"):
        with pytest.raises(ValueError, match="--tasks"):
            parse_task_ids(bad)


def _runner(policy: Any, specs: list[Any], *, on_result: Any = None, **kw: Any) -> list[dict[str, Any]]:
    out = []
    for s in specs:  # camera variants fail, the others succeed
        rec = {"suite": s.suite, "task_id": s.task_id, "init_state": s.init_state, "condition": s.condition,
               "seed": s.seed, "variant": s.variant, "success": s.condition != "liberoplus_camera", "steps": 1}  # fmt: skip
        if on_result is not None:
            on_result(rec)
        out.append(rec)
    return out


def test_callback_logs_official_axes_and_their_total_apart_from_runtime_shifts(tmp_path: Path) -> None:
    from lightning_vrob.report import load_run
    from lightning_vrob.report.tables import success_table

    base = CAM.split("_view_")[0]
    specs = [EpisodeSpec("libero_spatial", 0, 0, "liberoplus_camera", variant=f"{base}_view_{k}_0_100_0_0_initstate_0")
             for k in range(1, 4)]  # fmt: skip
    specs += [EpisodeSpec("libero_spatial", 0, 0, "liberoplus_robot", variant=f"{base}_view_0_0_100_0_0_initstate_{k}")
              for k in range(1, 3)]  # fmt: skip
    specs += [EpisodeSpec("libero_spatial", 0, 30)]
    cb = ClosedLoopEvalCallback(specs=specs, runner=_runner, dirpath=tmp_path / "cl", progress_bar=False, plots=False)
    trainer = L.Trainer(callbacks=[cb], max_epochs=1, limit_train_batches=1, limit_val_batches=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, default_root_dir=tmp_path)  # fmt: skip
    data = PooledViewData()
    trainer.fit(PooledLinearPolicy(("wrist",), lr=0.0), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    m = trainer.callback_metrics
    assert float(m["val/rollout/liberoplus_camera/success"]) == 0.0
    assert float(m["val/rollout/liberoplus_robot/success"]) == 1.0
    assert float(m["val/rollout/liberoplus_total/success"]) == pytest.approx(2 / 5)
    assert "val/rollout/shift_total/success" not in m  # no runtime shift ran
    assert cb.last is not None and cb.last.liberoplus_total.completed == 5
    run = load_run(tmp_path / "cl")
    assert sorted(run.rollouts["variant"].dropna()) == sorted(s.variant for s in specs if s.variant)
    table = success_table([run], official=True)
    assert table.attrs["kind"] == "success_official"
    assert table.loc[run.name, "Camera"] == 0.0 and table.loc[run.name, "Robot"] == 100.0
    assert table.loc[run.name, "Total"] == pytest.approx(40.0) and table.attrs["n"][run.name]["Total"] == 5
    assert table.loc[run.name, "Original"] == 100.0
    plain = success_table([run])  # the runtime-shift table never counts official variants
    assert plain[["Camera", "Robot", "Total"]].isna().all(axis=None)


def test_fresh_placements_are_their_own_episodes_and_held_out() -> None:
    fresh = EpisodeSpec("libero_spatial", 0, 3, start="fresh")
    fixed = EpisodeSpec("libero_spatial", 0, 3)
    assert fresh.key == fixed.key + "/fresh" and episode_key(fresh) != episode_key(fixed)
    assert check_train_overlap([fresh], {("libero_spatial", 0, 3)}) == []  # no fixed init state, no demo's start
    res = EpisodeResult.failed(fresh, "x")
    assert json.loads(res.to_json())["start"] == "fresh" and "start" not in json.loads(
        EpisodeResult.failed(fixed, "x").to_json()
    )
    assert EpisodeResult.from_dict(json.loads(res.to_json())).spec == fresh
    with pytest.raises(ValueError, match="start: expected 'fixed' or 'fresh'"):
        EpisodeSpec("libero_spatial", 0, 3, start="random")
    with pytest.raises(ValueError, match="start: an official LIBERO-Plus variant"):
        EpisodeSpec("libero_spatial", 0, 0, "liberoplus_camera", variant=CAM, start="fresh")


@pytest.mark.sim
def test_fresh_placements_are_seeded_and_unlike_any_fixed_init_state() -> None:
    import numpy as np

    from lightning_vrob.sim.envs import make_env

    env = make_env("libero_spatial", 0, render=False, wait_steps=0)
    try:
        states = []
        for seed in (5, 5, 6):
            env.reset(None, placement_seed=seed)
            states.append(env.get_state()[1:])  # without the time
        np.testing.assert_array_equal(states[0], states[1])
        assert not np.array_equal(states[0], states[2])
        fixed = env.init_states[:, 1:]
        assert np.abs(fixed - states[0]).max(axis=1).min() > 1e-3  # none of the 50 benchmark init states
        with pytest.raises(ValueError, match="placement_seed: give it with init_state=None"):
            env.reset(0, placement_seed=1)
    finally:
        env.close()


def _fit_once(cb: ClosedLoopEvalCallback, tmp_path: Path, datamodule: Any = None) -> L.Trainer:
    trainer = L.Trainer(callbacks=[cb], max_epochs=1, limit_train_batches=1, limit_val_batches=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, default_root_dir=tmp_path)  # fmt: skip
    data = PooledViewData()
    loaders = dict(train_dataloaders=DataLoader(data, batch_size=8), val_dataloaders=DataLoader(data, batch_size=16))
    if datamodule is not None:
        trainer.fit(PooledLinearPolicy(("wrist",), lr=0.0), datamodule=datamodule)
    else:
        trainer.fit(PooledLinearPolicy(("wrist",), lr=0.0), **loaders)
    return trainer


@pytest.mark.sim
def test_callback_official_variants_subsample_full_set_and_plan_file(tmp_path: Path) -> None:
    from lightning_vrob.sim.liberoplus_env import plan_liberoplus_variants

    kw = dict(runner=_runner, progress_bar=False, plots=False)
    sub = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=2, dirpath=tmp_path / "sub", **kw)
    again = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=2, **kw)
    assert [s.variant for s in sub.plan] == [s.variant for s in again.plan]  # seeded: the same at every evaluation
    assert sub.official_plan["variants"] == {a: 2 for a in ("camera", "robot", "language", "noise", "layout")}
    assert {r["axis"] for r in sub.official_plan["skipped"]} >= {"light", "background"}
    assert all(s.variant and s.condition.startswith("liberoplus_") and s.task_id == 0 for s in sub.plan)
    other = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=2, seed=1, **kw)
    assert [s.variant for s in other.plan] != [s.variant for s in sub.plan]
    full = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, official_variants="all", **kw)  # beside the product
    expected = plan_liberoplus_variants("libero_spatial", [0])
    assert [s.variant for s in full.plan if s.variant] == [t.name for t in expected.tasks]  # each variant once
    assert [s.condition for s in full.plan if not s.variant] == ["clean", "blackout_third", "blackout_wrist"]

    _fit_once(sub, tmp_path)
    folder = tmp_path / "sub" / "epoch=0-step=1"
    plan = json.loads((folder / "plan.json").read_text())
    assert plan == json.loads(json.dumps(sub.official_plan)) and plan["per_axis"] == 2
    recs = [json.loads(x) for x in (folder / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["variant"] for r in recs) == sorted(s.variant for s in sub.plan)
    assert sub.last is not None and sub.last.liberoplus_total.completed == 10
    assert sub.last.stats["liberoplus_camera"].rate == 0.0 and sub.last.stats["liberoplus_noise"].rate == 1.0


@pytest.mark.sim
def test_callback_official_variants_refuse_bad_values_and_training_starts(tmp_path: Path) -> None:
    for bad, match in ((0, "official_variants: expected None, 'all' or an int >= 1, got 0"),
                       ("some", "official_variants: expected None, 'all' or an int >= 1, got 'some'"),
                       (True, "official_variants: expected None, 'all'")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=bad, runner=_runner)
    with pytest.raises(ValueError, match=r"official_axes: expected a non-empty sequence of axes .* got \['weather'\]"):
        ClosedLoopEvalCallback(["libero_spatial"], [0], official_variants=1, official_axes=["weather"], runner=_runner)
    with pytest.raises(ValueError, match="official_variants: no runnable LIBERO-Plus variant .* skipped"):
        ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=1, official_axes=["light"],
                               runner=_runner)  # fmt: skip
    with pytest.raises(ValueError, match="conditions: expected a non-empty sequence"):
        ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], runner=_runner)  # empty without variants

    class Demos(L.LightningDataModule):  # trained from init state 0 of task 0, as LIBERO's own demos are
        train_init_states = [("libero_spatial", 0, 0)]

        def train_dataloader(self) -> DataLoader:
            return DataLoader(PooledViewData(), batch_size=8)

        def val_dataloader(self) -> DataLoader:
            return DataLoader(PooledViewData(), batch_size=16)

    kw = dict(runner=_runner, progress_bar=False, plots=False, official_axes=["camera", "layout"])
    with pytest.raises(ValueError, match=r"training episodes: \('libero_spatial', 0, 0\).*train_overlap='warn'"):
        _fit_once(ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=1, **kw), tmp_path, Demos())
    with pytest.warns(UserWarning, match="training episodes"):
        cb = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=1, train_overlap="warn",
                                    dirpath=tmp_path / "warned", **kw)  # fmt: skip
        _fit_once(cb, tmp_path, Demos())
    assert cb.last is not None and cb.last.liberoplus_total.completed == 2
    # layout variants start from their own init files: alone they pass the held-out check
    layout = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, [], official_variants=1, **{**kw, "official_axes":
                                    ["layout"]}, dirpath=tmp_path / "layout")  # fmt: skip
    _fit_once(layout, tmp_path, Demos())
    assert layout.last is not None and layout.last.liberoplus_total.completed == 1


def pid_runner(policy: Any, specs: list[Any], **kw: Any) -> list[dict[str, Any]]:
    """:func:`_runner` that also writes which variants this process rolled out (to ``$VROB_TEST_PID_DIR``)."""
    import os

    Path(os.environ["VROB_TEST_PID_DIR"], f"{os.getpid()}.json").write_text(json.dumps([s.variant for s in specs]))
    return _runner(policy, specs, **kw)


@pytest.mark.sim
@pytest.mark.slow
def test_vrob_validate_under_ddp_runs_every_official_variant_once(tmp_path: Path) -> None:
    """``vrob validate`` with two CPU processes: each rank rolls out its share, the records are merged once."""
    import os
    import subprocess
    import sys

    import yaml

    tests = Path(__file__).resolve().parent
    cb = {"class_path": "lightning_vrob.callbacks.ClosedLoopEvalCallback", "init_args": {
        "suites": ["libero_spatial"], "task_ids": [0], "conditions": [], "official_variants": "all",
        "official_axes": ["camera", "noise"], "runner": "test_liberoplus_eval.pid_runner",
        "dirpath": str(tmp_path / "cl"), "progress_bar": False, "plots": False}}  # fmt: skip
    cfg = {
        "trainer": {"accelerator": "cpu", "devices": 2, "strategy": "ddp", "logger": False,
                    "enable_checkpointing": False, "enable_progress_bar": False, "enable_model_summary": False,
                    "limit_val_batches": 1, "default_root_dir": str(tmp_path), "callbacks": [cb]},
        "model": {"class_path": "_toy.PooledLinearPolicy", "init_args": {"use_views": ["wrist"], "lr": 0.0}},
        "data": {"class_path": "_toy.PooledViewDataModule"},
    }  # fmt: skip
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tests), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "VROB_TEST_PID_DIR": str(tmp_path / "pids")}  # fmt: skip
    (tmp_path / "pids").mkdir()
    proc = subprocess.run([sys.executable, "-m", "lightning_vrob.cli", "validate", f"--config={tmp_path / 'cfg.yaml'}"],
                          cwd=tests, env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    from lightning_vrob.sim.liberoplus_env import plan_liberoplus_variants

    expected = [t.name for t in plan_liberoplus_variants("libero_spatial", [0], ["camera", "noise"]).tasks]
    folder = tmp_path / "cl" / "epoch=0-step=0"
    recs = [json.loads(x) for x in (folder / "episodes.jsonl").read_text().splitlines()]
    assert [r["variant"] for r in recs] == expected  # every variant once, in plan order
    assert [r["plan_index"] for r in recs] == list(range(len(expected)))
    shares = sorted(json.loads(f.read_text()) for f in (tmp_path / "pids").glob("*.json"))
    assert shares == sorted([expected[0::2], expected[1::2]])  # two processes, rank r ran plan[r::2]
    assert not list(folder.glob("*.partial*"))  # the ranks' progress logs merged into episodes.jsonl
    summary = json.loads((folder / "summary.json").read_text())
    from lightning_vrob.sim.liberoplus import liberoplus_axis

    n_cam = sum(liberoplus_axis(v) == "camera" for v in expected)
    assert summary["counts"]["liberoplus_camera/libero_spatial"]["episodes"] == n_cam  # reduced over both ranks
    assert json.loads((folder / "plan.json").read_text())["variants"] == {
        "camera": n_cam,
        "noise": len(expected) - n_cam,
    }
