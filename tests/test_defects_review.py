"""Issue 26, item 6: run folders of the two recipes, backbone location, view checks of the callbacks, options named
in recipe errors, safe checkpoint loads, real-number scalars as attack budgets."""

from __future__ import annotations

import functools
import importlib.util
import re
import sys
import tomllib
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
import yaml
from jsonargparse import CLI
from lightning.pytorch.callbacks import Callback

sys.path.insert(0, str(Path(__file__).parent))
from _toy import ToyPolicy, toy_loader, trainer_kwargs  # noqa: E402
from lightning_vrob.batch import BatchContractError, validate_views  # noqa: E402
from lightning_vrob.callbacks.fast_at import FastATCallback  # noqa: E402
from lightning_vrob.callbacks.view_swap import ViewSwapCallback  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PRESETS = sorted((ROOT / "recipes" / "configs").glob("*.yaml"))


pytestmark = pytest.mark.usefixtures("quiet_lightning")


def _main(script: str):
    name = script.removesuffix(".py") + "_recipe_review"
    spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / script)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # jsonargparse resolves the postponed annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod.main


def _dry(capsys, script: str, *args: str) -> dict:
    out = CLI(_main(script), as_positional=False, args=[*args, "--dry_run", "true"])
    capsys.readouterr()
    return out


def _refused(capsys, script: str, *args: str) -> str:
    with pytest.raises(SystemExit) as exc:
        _dry(capsys, script, *args)
    assert exc.value.code not in (0, None)
    return str(exc.value.code)


def _small(tmp_path: Path) -> list[str]:
    return [
        "--model.backbone", "cnn", "--data.source", "synthetic", "--train.output_dir", str(tmp_path / "runs"),
        "--data.cache_dir", str(tmp_path / "cache"),
    ]  # fmt: skip


# ------------------------------------------------------------------------------------- 1. run folders


def test_the_two_recipes_never_share_a_run_folder(capsys, tmp_path):
    small = _small(tmp_path)
    sft = str(ROOT / "recipes/configs/sft.yaml")
    oft = _dry(capsys, "qwen_oft.py", "--config", sft, *small)
    pi = _dry(capsys, "qwen_pi.py", "--config", sft, *small)  # qwen_pi.py's own docstring example
    assert Path(oft["run_dir"]) == tmp_path / "runs" / "qwen_oft_sft"
    assert Path(pi["run_dir"]) == tmp_path / "runs" / "qwen_pi_sft"
    # a continuation starts from its own recipe's SFT run, under the run's output_dir
    cont = str(ROOT / "recipes/configs/sft_at.yaml")
    (w_oft,) = _dry(capsys, "qwen_oft.py", "--config", cont, *small)["warnings"]
    (w_pi,) = _dry(capsys, "qwen_pi.py", "--config", cont, *small)["warnings"]
    assert str(tmp_path / "runs" / "qwen_oft_sft_init" / "checkpoints" / "last.ckpt") in w_oft
    assert str(tmp_path / "runs" / "qwen_pi_sft_init" / "checkpoints" / "last.ckpt") in w_pi
    # no preset (nor the recipes' defaults) names a folder both recipes would write, except cpu_policy.yaml: the
    # collapse study records that preset verbatim and refuses to resume when it changes (it sets its own run
    # names); a second recipe's fresh run there is refused (next test)
    from lightning_vrob.recipe.build import expand_run_names
    from lightning_vrob.recipe.config import ModelConfig, TrainConfig

    for preset in [None, *(p for p in PRESETS if p.name != "cpu_policy.yaml")]:
        train = (yaml.safe_load(preset.read_text()).get("train", {}) if preset else {}) | {"output_dir": "runs"}
        names = {head: expand_run_names(TrainConfig(**train), ModelConfig(head=head)) for head in ("oft", "flow")}
        assert names["oft"].run_name != names["flow"].run_name, preset
        if names["oft"].init_from:
            assert names["oft"].init_from != names["flow"].init_from, preset
            assert names["flow"].init_from.startswith("runs/qwen_pi_"), preset


def test_a_fresh_run_refuses_a_folder_that_holds_another_runs_checkpoint(capsys, tmp_path):
    small = _small(tmp_path)
    run_dir = tmp_path / "runs" / "qwen_pi_sft"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "last.ckpt").write_bytes(b"an earlier run")
    sft = str(ROOT / "recipes/configs/sft.yaml")
    msg = _refused(capsys, "qwen_pi.py", "--config", sft, *small)
    assert msg.startswith(f"error: --train.run_name: run folder {str(run_dir)!r} already holds checkpoints")
    assert "--train.ckpt_path last" in msg and "--train.overwrite true" in msg
    # resuming it, or saying overwrite, is allowed (the dry run says what overwrite will remove)
    assert _dry(capsys, "qwen_pi.py", "--config", sft, *small, "--train.ckpt_path", "last")["dry_run"]
    desc = _dry(capsys, "qwen_pi.py", "--config", sft, *small, "--train.overwrite", "true")
    assert any(w.startswith("--train.overwrite: the run folder") and str(run_dir) in w for w in desc["warnings"])
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()  # a dry run removes nothing
    # resuming and overwriting at once contradict each other
    msg = _refused(
        capsys, "qwen_pi.py", "--config", sft, *small, "--train.overwrite", "true", "--train.ckpt_path", "last"
    )
    assert "--train.overwrite: expected false when resuming" in msg
    # a real run with overwrite starts from an empty folder
    from lightning_vrob.recipe.build import prepare_run_dir
    from lightning_vrob.recipe.config import TrainConfig

    (run_dir / "csv").mkdir()
    (run_dir / "csv" / "metrics.csv").write_text("step,train/loss\n0,1.0\n")
    prepare_run_dir(run_dir, TrainConfig(overwrite=True), dry_run=False)
    assert run_dir.is_dir() and not any(run_dir.iterdir())


@pytest.mark.parametrize("name", ["", ".", "..", "a/b"])
def test_run_name_must_be_one_folder_name(capsys, tmp_path, name):
    msg = _refused(capsys, "qwen_oft.py", *_small(tmp_path), "--train.run_name", name)
    assert "--train.run_name: expected one folder name" in msg


# ------------------------------------------------------------------------------------- 2. backbone location


def _hf_env(monkeypatch, tmp_path: Path) -> Path:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.delenv("HUGGINGFACE_HUB_CACHE", raising=False)
    return tmp_path / "hf" / "hub"


def _fake_cached(cache: Path, repo: str, files: tuple[str, ...]) -> Path:
    """The layout huggingface_hub's cache uses: models--org--name/{refs/main, snapshots/<sha>/...}."""
    root = cache / ("models--" + repo.replace("/", "--"))
    sha = "0123456789abcdef0123456789abcdef01234567"
    (root / "refs").mkdir(parents=True)
    (root / "refs" / "main").write_text(sha)
    snap = root / "snapshots" / sha
    snap.mkdir(parents=True)
    for f in files:
        (snap / f).write_text("{}")
    return snap


def test_a_missing_hub_backbone_fails_fast_naming_the_option(capsys, tmp_path, monkeypatch):
    import time

    _hf_env(monkeypatch, tmp_path)
    t0 = time.perf_counter()
    msg = _refused(capsys, "qwen_oft.py", "--data.source", "synthetic", "--train.output_dir", str(tmp_path / "r"))
    assert time.perf_counter() - t0 < 20  # no hub retries
    assert msg.startswith("error: --model.backbone: 'Qwen/Qwen3.5-0.8B' is a Hugging Face hub id")
    assert "not in the local Hugging Face cache" in msg and "HF_HUB_OFFLINE=1" in msg
    assert str(tmp_path / "hf" / "hub") in msg and "hf download Qwen/Qwen3.5-0.8B" in msg


def test_dry_run_says_where_the_backbone_comes_from(capsys, tmp_path, monkeypatch):
    from lightning_vrob.recipe import RecipeConfigError
    from lightning_vrob.recipe import backbone as recipe_build
    from lightning_vrob.recipe.build import locate_backbone

    cache = _hf_env(monkeypatch, tmp_path)
    desc = _dry(capsys, "qwen_oft.py", *_small(tmp_path))
    assert desc["model"]["backbone"] == {"name": "cnn", "source": "built-in", "path": None}
    assert locate_backbone("tiny-qwen3.5")["source"] == "built-in"
    # a local folder
    local = tmp_path / "Qwen3.5-0.8B"
    local.mkdir()
    (local / "config.json").write_text("{}")
    assert locate_backbone(str(local)) == {"name": str(local), "source": "local path", "path": str(local)}
    with pytest.raises(RecipeConfigError, match=r"--model\.backbone: folder .* has no config\.json"):
        locate_backbone(str(tmp_path))
    with pytest.raises(RecipeConfigError, match=r"--model\.backbone: .*/no/such/folder.* does not exist"):
        locate_backbone("/no/such/folder")
    # the local Hugging Face cache (what huggingface_hub.try_to_load_from_cache finds)
    snap = _fake_cached(cache, "Qwen/Qwen3.5-0.8B", ("config.json", "model.safetensors"))
    found = locate_backbone("Qwen/Qwen3.5-0.8B")
    assert found == {"name": "Qwen/Qwen3.5-0.8B", "source": "hf cache", "path": str(snap)}
    _fake_cached(cache, "Qwen/Qwen3-VL-2B", ("config.json",))  # an interrupted download: no weights
    with pytest.raises(RecipeConfigError, match=r"--model\.backbone: 'Qwen/Qwen3-VL-2B' .* without its weights"):
        locate_backbone("Qwen/Qwen3-VL-2B")
    # online (faked: no network in tests): would be downloaded, or the hub is unreachable
    monkeypatch.setattr(recipe_build, "hub_offline", lambda: False)
    monkeypatch.setattr(recipe_build, "probe_hub", lambda repo: None)
    assert locate_backbone("Qwen/Qwen3-VL-4B") == {"name": "Qwen/Qwen3-VL-4B", "source": "download", "path": None}
    monkeypatch.setattr(recipe_build, "probe_hub", lambda repo: "the hub is unreachable (ConnectError: no route)")
    with pytest.raises(RecipeConfigError, match=r"--model\.backbone: 'Qwen/Qwen3-VL-4B' .* the hub is unreachable"):
        locate_backbone("Qwen/Qwen3-VL-4B")


# ------------------------------------------------------------------------------------- 3. views the callbacks edit


class _EditViews(Callback):
    """Puts ``fn(view)`` into the batch before the callbacks under test see it."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):  # type: ignore[override]
        batch["views"] = {k: self.fn(v) for k, v in batch["views"].items()}


_TO_255 = (lambda v: v * 255, r"views\['third'\]: expected values in \[0,1\], got range \[\d.*, 2\d\d.*\]")
_TO_UINT8 = (
    lambda v: (v * 255).to(torch.uint8),
    r"views\['third'\]: expected a float tensor in \[0,1\], got dtype torch.uint8",
)


@pytest.mark.parametrize(("fn", "match"), [_TO_255, _TO_UINT8], ids=["float255", "uint8"])
@pytest.mark.parametrize(
    "callback",
    [
        lambda: FastATCallback(eps=2 / 255, ramp_steps=0),
        lambda: FastATCallback(eps=2 / 255, ramp_steps=0, norm="l2"),
        lambda: ViewSwapCallback(prob=1.0, views="third"),
        lambda: ViewSwapCallback(prob=1.0, mode="dropout"),
    ],
    ids=["at-linf", "at-l2", "swap", "dropout"],
)
def test_callbacks_check_the_views_they_edit(callback, fn, match):
    trainer = L.Trainer(callbacks=[_EditViews(fn), callback()], **trainer_kwargs(max_steps=1))
    with pytest.raises(BatchContractError, match=match):
        trainer.fit(ToyPolicy(), toy_loader())


def test_view_check_is_the_batch_contracts():
    from lightning_vrob.batch import validate_view

    x = torch.rand(2, 3, 4, 4)
    assert validate_view(x, key="views['third']") == 2
    x[0, 0, 0, 0] = float("nan")
    with pytest.raises(BatchContractError, match=r"views\['third'\]: contains NaN or inf"):
        validate_view(x, key="views['third']")
    with pytest.raises(BatchContractError, match=r"views\['wrist'\]: contains NaN or inf"):
        validate_views({"third": torch.rand(2, 3, 4, 4), "wrist": torch.full((2, 3, 4, 4), float("-inf"))})
    with pytest.raises(BatchContractError, match=r"v: expected a Tensor \(B,3,H,W\), got list"):
        validate_view([1.0], key="v")


# ------------------------------------------------------------------------------------- 4. recipe errors name options


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--at.enabled", "true", "--at.eps", "2"], "--at.eps: expected a budget in [0, 1] pixel units"),
        (["--config", "recipes/configs/sft_at_swap.yaml", "--at.eps", "2"], "--at.eps: expected a budget in [0, 1]"),
        (["--at.enabled", "true", "--at.alpha", "0"], "--at.alpha: expected a step size > 0, got 0.0"),
        (["--swap.enabled", "true", "--swap.sample_prob", "2"], "--swap.sample_prob: expected a number in [0, 1]"),
        (["--probe.draws", "0"], "--probe.draws: expected"),
    ],
)
def test_dry_run_names_the_option_of_a_callback_error(capsys, tmp_path, args, message):
    msg = _refused(capsys, "qwen_oft.py", *_small(tmp_path), *args)
    assert msg.startswith(f"error: {message}"), msg


def test_dry_run_refuses_a_data_folder_without_a_dataset(capsys, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no demos here")
    small = [a if a != "synthetic" else str(empty) for a in _small(tmp_path)]
    msg = _refused(capsys, "qwen_oft.py", *small)
    assert msg.startswith(f"error: --data.source: directory {str(empty)!r} holds no dataset")
    assert "LeRobot" in msg and "notes.txt" in msg
    small = [a if a != "synthetic" else str(empty / "notes.txt") for a in _small(tmp_path)]
    msg = _refused(capsys, "qwen_oft.py", *small)
    assert msg.startswith("error: --data.source: expected an HDF5 file (.hdf5/.h5), a directory of them or a LeRobot")
    assert msg.endswith(f"{str(empty / 'notes.txt')!r} is a file that is not HDF5")


# ------------------------------------------------------------------------------------- 5. weights_only loads


def test_torch_floor_makes_weights_only_the_default():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (torch_dep,) = [d for d in deps if re.match(r"torch\b", d) and not d.startswith("torchmetrics")]
    assert torch_dep.replace(" ", "") == "torch>=2.6,<2.15"


def _record_loads(monkeypatch) -> list[Any]:
    seen: list[Any] = []
    real = torch.load

    def load(*args, **kwargs):
        seen.append(kwargs.get("weights_only"))
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "load", load)
    return seen


def test_load_from_checkpoint_loads_weights_only(tmp_path, monkeypatch):
    from tests.conftest import make_batch

    from lightning_vrob.module import MultiViewVLAModule

    m = MultiViewVLAModule(backbone="cnn", image_size=32, hidden_size=32, head_mlp_dim=32, warmup_steps=1)
    trainer = L.Trainer(**trainer_kwargs(tmp_path, max_steps=1))
    trainer.fit(m, torch.utils.data.DataLoader([make_batch(b=4, size=32)], batch_size=None))
    trainer.save_checkpoint(tmp_path / "m.ckpt")
    seen = _record_loads(monkeypatch)
    MultiViewVLAModule.load_from_checkpoint(tmp_path / "m.ckpt")
    assert seen == [True]
    with pytest.raises(TypeError, match="cannot be called on an instance"):
        m.load_from_checkpoint(tmp_path / "m.ckpt")


def test_recipe_and_cli_resume_with_weights_only(capsys, tmp_path, monkeypatch):
    from lightning_vrob.cli import cli_main
    from lightning_vrob.data import write_synthetic_libero_hdf5

    calls: list[dict] = []

    @functools.wraps(L.Trainer.fit)  # the CLI reads the method's arguments from its signature
    def fit(self, *args, **kwargs) -> None:
        calls.append(kwargs)

    monkeypatch.setattr(L.Trainer, "fit", fit)
    CLI(_main("qwen_oft.py"), as_positional=False, args=[*_small(tmp_path), "--probe.enabled", "false",
        "--data.episodes_per_task", "2", "--data.frame_size", "32", "--data.num_workers", "0",
        "--train.effective_batch_size", "null", "--train.accelerator", "cpu"])  # fmt: skip
    capsys.readouterr()
    assert calls[-1]["weights_only"] is True
    demos = write_synthetic_libero_hdf5(tmp_path / "demos.hdf5", num_demos=2, length=10, image_size=16)
    monkeypatch.setattr(sys, "argv", ["vrob"])
    args = ["--model.backbone=cnn", "--model.hidden_size=32", f"--data.paths={demos}", "--trainer.accelerator=cpu",
            f"--trainer.default_root_dir={tmp_path / 'cli'}"]  # fmt: skip
    cli_main(["fit", *args])
    assert calls[-1]["weights_only"] is True
    cli_main(["fit", *args, "--weights_only=false"])  # an explicit choice is kept
    assert calls[-1]["weights_only"] is False


# ------------------------------------------------------------------------------------- 6. real-number scalars


@pytest.mark.parametrize(
    "eps",
    [np.float32(2 / 255), np.float64(2 / 255), torch.tensor(2 / 255), torch.tensor(2 / 255, dtype=torch.float64)],
    ids=["np.float32", "np.float64", "tensor", "tensor64"],
)
def test_eps_accepts_real_number_scalars(eps):
    cb = FastATCallback(eps=eps, alpha=eps, ramp_steps=0)
    assert cb.eps_at(0) == pytest.approx({"third": 2 / 255, "wrist": 2 / 255})
    assert all(type(e) is float for e in cb.eps_at(0).values())
    per_view = FastATCallback(eps={"third": eps, "wrist": np.int64(0)}, ramp_steps=0)
    assert per_view.eps_at(0) == pytest.approx({"third": 2 / 255, "wrist": 0.0})
    assert FastATCallback(eps=eps * 255, norm="l2").eps_at(500)["wrist"] == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("eps", "match"),
    [
        ("0.01", r"eps: expected a real number \(int, float, numpy scalar or 0-d tensor\) for view 'third', got str"),
        (torch.tensor([0.1, 0.2]), r"eps: expected a real number .* got a Tensor of shape \(2,\)"),
        (torch.tensor(True), r"eps: expected a real number .* got a Tensor of shape \(\) and dtype torch.bool"),
        (np.bool_(True), r"eps: expected a real number .* got bool"),
        (None, r"eps: expected a real number .* got NoneType"),
        (np.float32(-1.0), "eps: expected a finite number >= 0 for view 'third', got -1.0"),
        (torch.tensor(float("nan")), "eps: expected a finite number >= 0 for view 'third', got nan"),
    ],
)
def test_eps_of_the_wrong_type_says_the_type(eps, match):
    with pytest.raises(ValueError, match=match):
        FastATCallback(eps=eps)


@pytest.mark.parametrize("module", ["lightning_vrob.batch", "lightning_vrob.recipe.run_dir", "lightning_vrob.attacks"])
def test_docstring_examples_of_the_changed_modules_run(module: str) -> None:
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
