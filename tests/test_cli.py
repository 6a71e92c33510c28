"""The LightningCLI entry point: the documented YAML trains a user's own module with callbacks by class_path."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from lightning_vrob.cli import DEFAULT_DATA, DEFAULT_MODEL, cli_main

DOCS = Path(__file__).resolve().parents[1] / "docs"
EXAMPLE = DOCS / "cli_example.yaml"


@pytest.fixture(autouse=True)
def _no_pytest_argv(monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", ["vrob"])  # LightningCLI warns when args and pytest's own argv both exist


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    from lightning_vrob.data.synthetic import write_synthetic_libero_suite

    d = tmp_path_factory.mktemp("demos")
    write_synthetic_libero_suite(d, num_tasks=2, num_demos=3, length=12, image_size=32)
    return d


def _cpu_sized_example(tmp_path: Path) -> Path:
    """The README's YAML with only its sizes scaled down for a CPU test (the probe's frame count is a list item)."""
    cfg = yaml.safe_load(EXAMPLE.read_text())
    paths = [cb["class_path"] for cb in cfg["trainer"]["callbacks"]]
    assert paths[:3] == [
        "lightning_vrob.callbacks.FastATCallback",
        "lightning_vrob.callbacks.ViewSwapCallback",
        "lightning_vrob.callbacks.ViewRelianceProbe",
    ]
    assert cfg["model"]["class_path"] == "my_policy.MyPolicy" and cfg["data"]["class_path"] == DEFAULT_DATA
    cfg["trainer"]["callbacks"][2]["init_args"].update(draws=1, per_draw=4, batch_size=4)
    out = tmp_path / "cli_example_cpu.yaml"
    out.write_text(yaml.safe_dump(cfg))
    return out


def _small_args(demos: Path, root: Path, steps: int) -> list[str]:
    return [
        f"--data.paths={demos}",
        "--data.batch_size=4",
        "--data.num_workers=0",
        "--data.image_size=32",
        "--model.image_size=32",
        f"--trainer.max_steps={steps}",
        "--trainer.precision=32",
        "--trainer.accumulate_grad_batches=1",
        "--trainer.val_check_interval=2",
        "--trainer.limit_val_batches=1",
        "--trainer.accelerator=cpu",
        "--trainer.enable_progress_bar=false",
        f"--trainer.default_root_dir={root}",
    ]


def test_example_yaml_trains_a_user_module_and_resumes(tmp_path: Path, demos: Path, monkeypatch) -> None:
    from lightning_vrob.callbacks import FastATCallback, ViewRelianceProbe, ViewSwapCallback
    from lightning_vrob.module import MultiViewVLAModule

    monkeypatch.syspath_prepend(str(DOCS))  # where my_policy.py lives (the CLI adds the working folder too)
    cfg = _cpu_sized_example(tmp_path)
    root = tmp_path / "run"
    cli = cli_main(["fit", f"--config={cfg}", *_small_args(demos, root, 4)])
    model, trainer = cli.model, cli.trainer
    assert type(model).__name__ == "MyPolicy" and not isinstance(model, MultiViewVLAModule)
    assert trainer.global_step == 4
    by_type = {type(cb): cb for cb in trainer.callbacks}
    assert by_type[FastATCallback].state_dict()["batches_seen"] == 4  # the callbacks ran on the user's module
    assert by_type[ViewSwapCallback].state_dict()["batches_seen"] == 4
    probe = by_type[ViewRelianceProbe]
    assert len(probe.history) == 2 and "d_mean" in str(probe.history[-1])
    assert "val/probe/grad_share_third" in trainer.callback_metrics
    (ckpt,) = root.glob("lightning_logs/version_0/checkpoints/last.ckpt")
    saved = yaml.safe_load((root / "lightning_logs/version_0/config.yaml").read_text())
    assert saved["model"]["class_path"] == "my_policy.MyPolicy" and saved["seed_everything"] == 0

    val = cli_main(["validate", f"--config={cfg}", *_small_args(demos, root, 4), f"--ckpt_path={ckpt}"])
    assert "val/loss" in val.trainer.callback_metrics

    resumed = cli_main(["fit", f"--config={cfg}", *_small_args(demos, root, 6), f"--ckpt_path={ckpt}"])
    assert resumed.trainer.global_step == 6
    rb = {type(cb): cb for cb in resumed.trainer.callbacks}
    assert rb[FastATCallback].state_dict()["batches_seen"] == 6  # counters restored, then two more batches
    before = torch.load(ckpt, weights_only=True)["state_dict"]
    after = resumed.model.state_dict()
    assert before.keys() == after.keys() and any(not torch.equal(before[k], after[k]) for k in before)


def test_defaults_are_the_librarys_module_and_datamodule(tmp_path: Path, demos: Path) -> None:
    from lightning_vrob.data import MultiViewDataModule
    from lightning_vrob.module import MultiViewVLAModule

    cli = cli_main(
        [
            "--model.backbone=cnn",
            "--model.image_size=32",
            "--model.hidden_size=32",
            f"--data.paths={demos}",
            "--trainer.callbacks+=lightning_vrob.callbacks.FastATCallback",
            "--trainer.callbacks.eps=0.0078",
            "--trainer.callbacks+=lightning_vrob.callbacks.ClosedLoopEvalCallback",
            "--trainer.callbacks.suites=[libero_object]",
            "--trainer.callbacks+=lightning_vrob.callbacks.CollapseAlarm",
            "--trainer.max_steps=7",
            f"--trainer.default_root_dir={tmp_path}",
        ],
        run=False,
    )
    assert type(cli.model) is MultiViewVLAModule and cli.model.hparams.backbone == "cnn"
    assert type(cli.datamodule) is MultiViewDataModule
    assert cli.trainer.max_steps == 7
    names = [type(cb).__name__ for cb in cli.trainer.callbacks]
    assert {"FastATCallback", "ClosedLoopEvalCallback", "CollapseAlarm"} <= set(names)
    (at,) = [cb for cb in cli.trainer.callbacks if type(cb).__name__ == "FastATCallback"]
    assert at.eps_at(10_000) == pytest.approx({"third": 0.0078, "wrist": 0.0078})  # after the ramp
    assert DEFAULT_MODEL == "lightning_vrob.module.MultiViewVLAModule"


def test_only_fit_and_validate_and_bad_values_name_the_key(tmp_path: Path, demos: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        cli_main(["test", f"--data.paths={demos}"])
    assert "invalid choice: 'test'" in capsys.readouterr().err
    # heads are a registry (register_head): an unknown name is refused by the module, naming the option and the
    # registered heads (jsonargparse carries the module's error in its own)
    with pytest.raises(ValueError, match=r"head: expected one of \['flow', 'oft'\] \(see register_head\), got 'mlp'"):
        cli_main(["fit", "--model.backbone=cnn", "--model.head=mlp", f"--data.paths={demos}"])


def test_vrob_console_script_is_declared() -> None:
    scripts = {ep.name: ep.value for ep in importlib.metadata.entry_points(group="console_scripts")}
    if "vrob" not in scripts:  # an editable install made before the entry point existed
        text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
        assert 'vrob = "lightning_vrob.cli:main"' in text
        pytest.skip("the installed metadata predates the `vrob` entry point: reinstall with pip install -e .")
    assert scripts["vrob"] == "lightning_vrob.cli:main"


@pytest.mark.slow
def test_python_m_entry_point_help() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "lightning_vrob.cli", "--help"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "{fit,validate}" in proc.stdout
