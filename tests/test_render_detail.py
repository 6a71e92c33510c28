"""The render detail is part of the protocol: data records it, evaluation checks it, results never mix two."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader

from _toy import PooledLinearPolicy, PooledViewData
from lightning_vrob.callbacks import ClosedLoopEvalCallback
from lightning_vrob.data.synthetic import write_synthetic_libero_hdf5


def _set_detail(path: Path, detail: str) -> Path:
    with h5py.File(path, "r+") as f:
        gen = json.loads(f["data"].attrs["lightning_vrob_generator"])
        gen["mesh_detail"] = detail
        f["data"].attrs["lightning_vrob_generator"] = json.dumps(gen)
    return path


def _demo_file(tmp_path: Path, name: str, detail: str | None) -> Path:
    p = write_synthetic_libero_hdf5(tmp_path / f"{name}_demo.hdf5", num_demos=2, length=12, image_size=32,
                                    benchmark=("libero_spatial", 0), init_states=[0, 1])  # fmt: skip
    return p if detail is None else _set_detail(p, detail)


def test_sources_read_the_recorded_detail_and_default_to_full(tmp_path):
    from lightning_vrob.data.sources.hdf5 import HDF5Source as LiberoHDF5Source

    assert {ep.render_detail for ep in LiberoHDF5Source(_demo_file(tmp_path, "old", None)).episodes} == {"full"}
    reduced = LiberoHDF5Source(_demo_file(tmp_path, "new", "faces<=1000"))
    assert {ep.render_detail for ep in reduced.episodes} == {"faces<=1000"}


def test_datamodule_reports_the_training_frames_details(tmp_path):
    from lightning_vrob.data import MultiViewDataModule

    dm = MultiViewDataModule([_demo_file(tmp_path, "a", "faces<=1000")], batch_size=2, chunk_len=4, image_size=32,
                             num_workers=0, val_fraction=0.0)  # fmt: skip
    dm.setup("fit")
    assert dm.render_details == frozenset({"faces<=1000"})


def _runner(policy: Any, specs: list[Any], *, mesh_detail: Any = None, on_result: Any = None, **kw: Any) -> list:
    _runner.detail = mesh_detail
    return [{"suite": s.suite, "condition": s.condition, "success": True} for s in specs]


class _Data(L.LightningDataModule):
    def __init__(self, details: frozenset[str]) -> None:
        super().__init__()
        self.render_details = details

    def val_dataloader(self) -> DataLoader:
        return DataLoader(PooledViewData(4), batch_size=4)


def _validate(tmp_path: Path, cb: ClosedLoopEvalCallback, details: frozenset[str]) -> None:
    trainer = L.Trainer(callbacks=[cb], logger=False, enable_progress_bar=False, enable_model_summary=False,
                        default_root_dir=tmp_path, accelerator="cpu")  # fmt: skip
    trainer.validate(PooledLinearPolicy(), datamodule=_Data(details), verbose=False)


def _cb(tmp_path: Path, **kw: Any) -> ClosedLoopEvalCallback:
    return ClosedLoopEvalCallback(["libero_spatial"], [0], 1, ["clean"], runner=_runner, plots=False,
                                  progress_bar=False, dirpath=tmp_path / "cl", **kw)  # fmt: skip


def test_evaluation_at_another_detail_than_the_training_frames_raises_or_warns(tmp_path):
    with pytest.raises(ValueError, match=r"mesh_detail: the training frames were rendered at mesh detail "
                       r"\['faces<=1000'\], this evaluation renders at 'full'.*render_detail_check='warn'"):  # fmt: skip
        _validate(tmp_path, _cb(tmp_path), frozenset({"faces<=1000"}))
    with pytest.warns(
        UserWarning, match=r"rendered at mesh detail \['full'\], this evaluation renders at 'faces<=500'"
    ):
        _validate(tmp_path, _cb(tmp_path, mesh_detail=500, render_detail_check="warn"), frozenset({"full"}))
    assert _runner.detail == 500  # the runner renders at the callback's detail
    _validate(tmp_path, _cb(tmp_path, mesh_detail="faces<=1000"), frozenset({"faces<=1000"}))  # matching: runs


def test_detail_options_are_checked(tmp_path):
    with pytest.raises(ValueError, match=r"mesh_detail: expected 'full' or a face budget"):
        _cb(tmp_path, mesh_detail=3)
    with pytest.raises(ValueError, match=r"render_detail_check: expected 'raise' or 'warn', got 'off'"):
        _cb(tmp_path, render_detail_check="off")
    with pytest.raises(ValueError, match=r"runner_kwargs: 'mesh_detail' is an argument of ClosedLoopEvalCallback"):
        _cb(tmp_path, runner_kwargs={"mesh_detail": 1000})

    def old_runner(policy, specs, **_unused_but_named):  # noqa: ANN001 - accepts everything: fine
        return [{"suite": s.suite, "condition": s.condition, "success": True} for s in specs]

    def strict_runner(policy, specs, num_workers=1):  # noqa: ANN001 - cannot render at a reduced detail
        return []

    cb = ClosedLoopEvalCallback(["libero_spatial"], [0], 1, ["clean"], runner=strict_runner, mesh_detail=1000,
                                plots=False, progress_bar=False, dirpath=tmp_path / "s")  # fmt: skip
    with pytest.raises(ValueError, match=r"mesh_detail: 'faces<=1000' needs a runner that accepts mesh_detail"):
        _validate(tmp_path, cb, frozenset({"faces<=1000"}))
    # a reduced detail is a different evaluation: another plan hash, so no folder of the other detail is resumed
    assert _cb(tmp_path, mesh_detail=1000)._plan_hash != _cb(tmp_path)._plan_hash
    assert _cb(tmp_path, mesh_detail="full")._plan_hash == _cb(tmp_path)._plan_hash


def test_results_of_two_details_are_never_merged(tmp_path):
    from lightning_vrob.sim.rollout import EpisodeResult, EpisodeSpec, RolloutOptions, RolloutScheduler

    spec = EpisodeSpec("libero_spatial", 0, 30)
    path = tmp_path / "r.jsonl"
    done = EpisodeResult(spec.suite, spec.task_id, spec.init_state, spec.condition, spec.seed, None, True, 5, 1.0)
    path.write_text(done.to_json() + "\n")  # recorded before the field existed would read as "full" too

    class Policy:
        def predict_action_chunk(self, views, instruction, proprio=None):
            return torch.zeros(len(instruction), 8, 7)

    with pytest.raises(ValueError, match=r"results_path: .* holds episodes rendered at mesh detail \['full'\], this "
                       r"run renders at 'faces<=1000'"):  # fmt: skip
        RolloutScheduler(Policy(), RolloutOptions(results_path=path, mesh_detail=1000)).run([spec])
    # the same detail: the recorded episode is returned, nothing runs
    got = RolloutScheduler(Policy(), RolloutOptions(results_path=path)).run([spec])
    assert got[0].success and got[0].mesh_detail == "full"
    with pytest.raises(ValueError, match=r"mesh_detail: expected 'full' or a face budget"):
        RolloutOptions(mesh_detail="half")


def test_recipe_keys_demos_by_detail_and_evaluates_at_the_datas_detail(tmp_path):
    from lightning_vrob.recipe import DataConfig, RecipeConfig, RolloutConfig
    from lightning_vrob.recipe.build import RecipeConfigError, demo_cache_dir, eval_mesh_detail, validate_config

    full = DataConfig(cache_dir=str(tmp_path), frame_size=128)
    reduced = DataConfig(cache_dir=str(tmp_path), frame_size=128, mesh_detail=1000)
    assert demo_cache_dir(full, "libero_spatial").name == "libero_spatial_128px"  # caches of before stay valid
    assert demo_cache_dir(reduced, "libero_spatial").name == "libero_spatial_128px_faces1000"
    assert eval_mesh_detail(reduced, RolloutConfig()) == 1000  # null follows the generated demos
    assert eval_mesh_detail(DataConfig(source=str(tmp_path), mesh_detail=1000), RolloutConfig()) == "full"
    assert eval_mesh_detail(reduced, RolloutConfig(mesh_detail="full")) == "full"
    with pytest.raises(RecipeConfigError, match=r"--data.mesh_detail: expected 'full' or a face budget"):
        validate_config(RecipeConfig(data=DataConfig(mesh_detail=7)))
    with pytest.raises(RecipeConfigError, match=r"--rollout.mesh_detail: expected 'full' or a face budget"):
        validate_config(RecipeConfig(rollout=RolloutConfig(enabled=True, mesh_detail="coarse")))


def test_generation_never_mixes_details_in_one_file(tmp_path):
    from lightning_vrob.data.generate import _check_detail, _recorded_detail

    old = _demo_file(tmp_path, "old", None)  # a file written before the detail was recorded: full
    with h5py.File(old, "r+") as f:
        gen = json.loads(f["data"].attrs["lightning_vrob_generator"])
        gen.pop("mesh_detail", None)
        f["data"].attrs["lightning_vrob_generator"] = json.dumps(gen)
    assert _recorded_detail(old) == "full" and _recorded_detail(tmp_path / "absent.hdf5") is None
    _check_detail([old, tmp_path / "absent.hdf5"], "full")
    with pytest.raises(ValueError, match=r"mesh_detail: .*old_demo.hdf5' holds demos rendered at mesh detail 'full', "
                       r"this run renders at 'faces<=1000'; demos of two details are never mixed"):  # fmt: skip
        _check_detail([old], "faces<=1000")
