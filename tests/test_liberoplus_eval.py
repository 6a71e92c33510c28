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
