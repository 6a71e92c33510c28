"""The recipe CLIs: --help documents every option, and every preset YAML parses to the paper's values."""

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from jsonargparse import CLI

ROOT = Path(__file__).resolve().parents[1]
PRESETS = sorted((ROOT / "recipes" / "configs").glob("*.yaml"))


def _cli(script: str, *args: str) -> str:
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / script), *args], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.parametrize("script", ["qwen_oft.py", "qwen_pi.py"])
def test_help_documents_every_option(script):
    text = " ".join(_cli(script, "--help").split())
    for opt in (
        "--data.source",
        "--model.lora_r",
        "--train.max_steps",
        "--at.eps",
        "--swap.prob",
        "--probe.per_draw",
        "--rollout.conditions",
        "--train.ckpt_path",
    ):
        assert opt in text
    # every option line carries a description, not only its type
    assert "(type: str, default: Qwen/Qwen3.5-0.8B)" in text and "LoRA rank (paper: 32)" in text


def _recipe_main():
    spec = importlib.util.spec_from_file_location("qwen_oft_recipe", ROOT / "recipes" / "qwen_oft.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # jsonargparse resolves the postponed annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod.main


def _print_config(capsys, main, *args: str) -> dict:
    """The recipe's own CLI (as `python recipes/qwen_oft.py ... --print_config`), in process."""
    with pytest.raises(SystemExit) as exc:
        CLI(main, as_positional=False, args=[*args, "--print_config"])
    assert exc.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


PAPER_SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]


def test_presets_parse_with_paper_values(capsys):
    assert len(PRESETS) >= 14
    main = _recipe_main()
    cfgs = {p.stem: _print_config(capsys, main, "--config", str(p)) for p in PRESETS}
    paper = [k for k in cfgs if k not in ("cpu_demo", "cpu_policy")]
    for name in paper:  # Sec. 4.1 / App. B: one policy on the four LIBERO suites, evaluated on the four
        c = cfgs[name]
        assert c["data"]["suites"] == PAPER_SUITES and c["rollout"]["suites"] == PAPER_SUITES, name
        assert c["data"]["random_shift"] == 0 and c["data"]["action_noise"] == 0.0, name
        assert c["probe"]["at_start"] and c["probe"]["eps"] == pytest.approx(2 / 255), name  # App. C
        assert c["rollout"]["init_states"] is None and c["rollout"]["action_horizon"] == 8, name
    assert cfgs["sft"]["train"]["max_steps"] == 30000 and not cfgs["sft"]["at"]["enabled"]
    assert not cfgs["sft"]["swap"]["enabled"]
    at = cfgs["direct_at"]["at"]
    assert at["enabled"] and at["norm"] == "linf" and at["eps"] == pytest.approx(1 / 255) and at["prob"] == 1.0
    assert at["views"] == "both" and at["ramp_steps"] == 500 and at["steps"] == 1 and at["alpha"] is None
    assert cfgs["direct_at"]["train"]["max_steps"] == 30000 and cfgs["direct_at"]["train"]["init_from"] is None
    assert cfgs["sft_init"]["train"]["max_steps"] == 3750
    for cont in ("sft_continue", "sft_at", "sft_swap", "sft_at_swap", "sft_at_dropout"):  # Table 7: +10k from SFT
        t = cfgs[cont]["train"]
        assert t["max_steps"] == 10000 and t["init_from"].endswith("sft_init/checkpoints/last.ckpt"), cont
    assert cfgs["sft_at"]["at"]["enabled"] and cfgs["sft_at"]["at"]["prob"] == 1.0
    assert not cfgs["sft_at"]["swap"]["enabled"]
    assert cfgs["sft_swap"]["swap"]["enabled"] and not cfgs["sft_swap"]["at"]["enabled"]
    assert cfgs["sft_swap"]["swap"]["prob"] == 0.25 and cfgs["sft_swap"]["swap"]["mode"] == "swap"
    both = cfgs["sft_at_swap"]
    assert both["at"]["prob"] == 0.75 and both["swap"]["prob"] == 0.25 and both["swap"]["exclusive_with_at"]
    assert both["at"]["eps"] == pytest.approx(1 / 255) and both["at"]["enabled"] and both["swap"]["enabled"]
    assert cfgs["sft_at_dropout"]["swap"]["mode"] == "dropout" and cfgs["sft_at_dropout"]["swap"]["prob"] == 0.25
    assert cfgs["sft_at_dropout"]["at"]["prob"] == 0.75
    for placement, views in (("at_third_only", "third"), ("at_wrist_only", "wrist")):  # App. C attack placement
        a = cfgs[placement]["at"]
        assert a["enabled"] and a["views"] == views and a["eps"] == pytest.approx(2 / 255) and a["norm"] == "linf"
        assert cfgs[placement]["train"]["max_steps"] == 10000
    assert cfgs["at_linf_2"]["at"]["eps"] == pytest.approx(2 / 255) and cfgs["at_linf_2"]["at"]["norm"] == "linf"
    assert cfgs["at_l2_eps1"]["at"]["norm"] == "l2" and cfgs["at_l2_eps1"]["at"]["eps"] == 1.0
    assert cfgs["at_l2_eps2"]["at"]["norm"] == "l2" and cfgs["at_l2_eps2"]["at"]["eps"] == 2.0
    # defaults are the paper's (Tables 6-7)
    m, t = cfgs["sft"]["model"], cfgs["sft"]["train"]
    assert (m["lora_r"], m["lora_alpha"], m["lora_dropout"], m["lr_backbone"], m["lr_head"]) == (
        32,
        64,
        0.05,
        1e-4,
        2e-5,
    )
    assert (m["chunk_len"], m["image_size"], m["warmup_steps"], t["effective_batch_size"]) == (8, 256, 300, 128)
    assert t["precision"] == "bf16-mixed"
    for cpu in ("cpu_demo", "cpu_policy"):  # the testbed: small CNN, held-out episodes, libero_spatial 0-3
        c = cfgs[cpu]
        assert c["model"]["backbone"] == "cnn" and c["data"]["suites"] == ["libero_spatial"], cpu
        assert c["data"]["tasks"] == [0, 1, 2, 3] == c["rollout"]["tasks"], cpu
        assert min(c["rollout"]["init_states"]) >= 30 and c["rollout"]["enabled"], cpu
        assert {"clean", "blackout_third", "blackout_wrist"} <= set(c["rollout"]["conditions"]), cpu


def test_bad_option_value_is_reported(capsys):
    with pytest.raises(SystemExit) as exc:
        CLI(_recipe_main(), as_positional=False, args=["--at.norm", "l1", "--print_config"])
    assert exc.value.code == 2 and "at.norm" in capsys.readouterr().err


def _dry_run(capsys, *args: str) -> dict:
    """``python recipes/qwen_oft.py ... --dry_run true`` in process (one import of torch for every preset)."""
    out = CLI(_recipe_main(), as_positional=False, args=[*args, "--dry_run", "true"])
    capsys.readouterr()
    return out


@pytest.mark.slow
def test_every_preset_dry_runs(capsys, tmp_path):
    """Every preset builds its data module, policy, callbacks and Trainer and exits before writing anything."""
    for preset in PRESETS:
        desc = _dry_run(
            capsys,
            "--config",
            str(preset),
            "--model.backbone",
            "tiny-qwen3.5",
            "--data.source",
            "synthetic",
            "--train.output_dir",
            str(tmp_path / "runs"),
            "--data.cache_dir",
            str(tmp_path / "cache"),
        )
        assert desc["dry_run"] and desc["model"]["trainable_parameters"] > 0, preset.name
        names = [c["callback"] for c in desc["callbacks"]]
        cfg = yaml.safe_load(preset.read_text())
        assert ("FastATCallback" in names) == bool(cfg.get("at", {}).get("enabled")), preset.name
        assert ("ViewSwapCallback" in names) == bool(cfg.get("swap", {}).get("enabled")), preset.name
        if cfg.get("train", {}).get("init_from"):  # its SFT checkpoint does not exist yet: said, not fatal
            assert any("--train.init_from" in w for w in desc["warnings"]), preset.name
        assert not (tmp_path / "runs").exists() and not (tmp_path / "cache").exists(), preset.name  # nothing written


def test_dry_run_from_the_command_line_exits_zero(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "qwen_oft.py"), "--config", "recipes/configs/sft_at_swap.yaml",
         "--model.backbone", "cnn", "--data.source", "synthetic", "--train.output_dir", str(tmp_path),
         "--dry_run", "true"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout[out.stdout.index("{") :])["dry_run"] and not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--train.loggers", "[csv,mlflow]", "--train.loggers: expected a non-empty list"),
        ("--rollout.conditions", "[clean,blackout_left]", "--rollout.conditions: condition: expected"),
        ("--data.suites", "[libero_spatial,libero_101]", "--data.suites: unknown suite"),
        ("--data.source", "/no/such/dataset", "--data.source: '/no/such/dataset' is neither"),
        ("--train.ckpt_path", "/no/such.ckpt", "--train.ckpt_path: checkpoint '/no/such.ckpt' does not exist"),
        ("--data.normalization", "minmax", "--data.normalization: expected one of"),
        ("--rollout.action_horizon", "9", "--rollout.action_horizon: expected 1..model.chunk_len=8"),
        ("--swap.prob", "0.5", "--swap.prob: swap_prob: at_prob + swap_prob must be <= 1"),
        ("--rollout.official_variants", "some", "--rollout.official_variants: expected null, all or an int >= 1"),
        ("--rollout.official_axes", "[camera,weather]", "--rollout.official_axes: expected axes from"),
    ],
)
def test_dry_run_names_a_bad_option(capsys, option, value, message):
    args = ["--config", "recipes/configs/sft_at_swap.yaml"] if option == "--swap.prob" else []  # AT 0.75 + swap
    args += ["--model.backbone", "cnn", option, value]
    if option.startswith("--rollout"):
        args += ["--rollout.enabled", "true"]
    with pytest.raises(SystemExit) as exc:
        _dry_run(capsys, *args)
    assert exc.value.code != 0 and message in str(exc.value.code)


def test_recipe_config_bundles_the_groups_run_takes(tmp_path):
    # RecipeConfig is the one list of the seven groups: run's parameters (collapse_study calls run(**groups)) and
    # config.json's keys follow it
    import inspect

    from lightning_vrob.recipe import DataConfig, RecipeConfig, TrainConfig, run
    from lightning_vrob.recipe.build import RecipeConfigError, validate_config

    groups = [f.name for f in dataclasses.fields(RecipeConfig)]
    assert groups == ["data", "model", "train", "at", "swap", "probe", "rollout"]
    assert [p for p in inspect.signature(run).parameters if p not in ("dry_run", "prepare_data")] == groups
    assert list(dataclasses.asdict(RecipeConfig())) == groups
    assert validate_config(RecipeConfig(data=DataConfig(source="synthetic"))) == []
    # checked group by group, the first bad option named: data before train
    bad = RecipeConfig(data=DataConfig(source="synthetic", batch_size=0), train=TrainConfig(loggers=[]))
    with pytest.raises(RecipeConfigError, match=r"--data\.batch_size: expected an int >= 1, got 0"):
        validate_config(bad)
    missing = str(tmp_path / "sft.ckpt")
    later = RecipeConfig(data=DataConfig(source="synthetic"), train=TrainConfig(init_from=missing))
    (warning,) = validate_config(later, dry_run=True)  # a dry run says it; a real run refuses
    assert warning.startswith("--train.init_from: checkpoint")
    with pytest.raises(RecipeConfigError, match=r"--train\.init_from: checkpoint .* does not exist"):
        validate_config(later)


# Arguments the recipe derives itself instead of exposing: schedule windows/seeds (from train.seed and the
# AT/Swap composition), the probe's data (the datamodule), the plan and the runner (from the rollout group).
# `name` (a per-instance metric prefix) matters only with several instances of one callback: a Trainer built by
# hand or by the LightningCLI, not the recipe's single instance.
_DERIVED = {
    "FastATCallback": {"schedule_seed", "schedule_offset", "name"},
    "ViewSwapCallback": {"schedule_seed", "schedule_offset", "name"},
    "ViewRelianceProbe": {"dataset", "collate_fn", "every_n_epochs", "name"},
    # low/high from probe.alarm_threshold (the band [1 - t, t]), bands from probe.alarm_reference's probe history
    "CollapseAlarm": {"low", "high", "bands", "name"},
    "ClosedLoopEvalCallback": {
        "task_ids", "init_states", "specs", "every_n_epochs", "every_n_steps", "runner", "runner_kwargs",
        "dirpath", "seed", "carry_forward", "name", "substitution_bank",  # the bank: from the training data
    },
}  # fmt: skip
_RENAMED = {
    "ViewRelianceProbe": lambda n: n,
    "CollapseAlarm": lambda n: "alarm_" + n,
}


def test_every_public_callback_option_is_in_the_recipe():
    import inspect

    from lightning_vrob import callbacks as cb
    from lightning_vrob.recipe import FastATConfig, ProbeConfig, RolloutConfig, ViewSwapConfig

    groups = {
        "FastATCallback": FastATConfig,
        "ViewSwapCallback": ViewSwapConfig,
        "ViewRelianceProbe": ProbeConfig,
        "CollapseAlarm": ProbeConfig,
        "ClosedLoopEvalCallback": RolloutConfig,
    }
    for name, config in groups.items():
        fields = {f.name for f in dataclasses.fields(config)}
        params = [p for p in inspect.signature(getattr(cb, name).__init__).parameters if p not in ("self", "kwargs")]
        rename = _RENAMED.get(name, lambda n: n)
        missing = [p for p in params if p not in _DERIVED.get(name, set()) and rename(p) not in fields]
        assert not missing, f"{name}: {missing} have no field in {config.__name__}"


def test_forwarded_config_fields_are_callback_arguments(tmp_path):
    # build_callbacks passes these groups' fields to the callbacks by name: each must be an argument there
    import inspect

    from lightning_vrob import callbacks as cb
    from lightning_vrob.recipe import FastATConfig, ProbeConfig, RolloutConfig, TrainConfig, ViewSwapConfig
    from lightning_vrob.recipe.build import build_callbacks, callback_kwargs

    probe = ProbeConfig()
    alarm = [f.name for f in dataclasses.fields(probe) if f.name.startswith("alarm")]
    for callback, kwargs in (
        (cb.FastATCallback, callback_kwargs(FastATConfig(), "enabled", "prob")),
        (cb.ViewSwapCallback, callback_kwargs(ViewSwapConfig(), "enabled", "exclusive_with_at")),
        (cb.ViewRelianceProbe, callback_kwargs(probe, "enabled", *alarm)),
    ):
        params = inspect.signature(callback.__init__).parameters
        assert kwargs and not [k for k in kwargs if k not in params], (callback.__name__, sorted(kwargs))
    swap = ViewSwapConfig(enabled=True, prob=0.3, mode="dropout", views="wrist", sample_prob=0.5, seed=7)
    probe = ProbeConfig(draws=2, per_draw=16, eps=1 / 255, batch_size=8, seed=None, at_start=False)
    off = RolloutConfig(enabled=False)
    s, p = build_callbacks(FastATConfig(), swap, probe, off, TrainConfig(seed=5), tmp_path)[:2]
    assert (s.prob, s.mode, s.views, s.sample_prob, s.seed, s.schedule.seed) == (0.3, "dropout", "wrist", 0.5, 7, 5)
    assert (p._draws, p._per_draw, p._eps, p._batch_size, p._seed) == (2, 16, 1 / 255, 8, 5)
    at = FastATConfig(enabled=True, eps=2 / 255, steps=3, norm="linf", guard_every_n_steps=4, seed=9)
    (a,) = build_callbacks(at, ViewSwapConfig(), ProbeConfig(enabled=False), off, TrainConfig(seed=5), tmp_path)[:1]
    assert (a.steps, a.eps_at(10**6)["third"], a.guard_every_n_steps, a.seed, a.schedule.seed) == (3, 2 / 255, 4, 9, 5)


def test_alarm_bands_from_a_reference_checkpoint(tmp_path):
    import torch

    from lightning_vrob.callbacks import CollapseAlarm, ViewRelianceProbe, reference_bands
    from lightning_vrob.recipe import (
        DataConfig,
        FastATConfig,
        ProbeConfig,
        RecipeConfig,
        RolloutConfig,
        TrainConfig,
        ViewSwapConfig,
    )
    from lightning_vrob.recipe.build import RecipeConfigError, build_callbacks, validate_config

    # a checkpoint's callback states as Lightning saves them: {state_key: callback.state_dict()}
    probe = ViewRelianceProbe(draws=1, per_draw=4)
    g, b = "val/probe/grad_share_third", "val/probe/blackout_share_third"
    probe.history = [{"step": 0.0, g: 0.05, b: 0.9}, {"step": 1000.0, g: 0.3, b: 0.4}, {"step": 2000.0, g: 0.4, b: 0.2}]
    ckpt = tmp_path / "sft.ckpt"
    torch.save({"global_step": 2000, "callbacks": {probe.state_key: probe.state_dict()}}, ckpt)

    def alarm(**kw):
        cbs = build_callbacks(FastATConfig(), ViewSwapConfig(), ProbeConfig(alarm=True, **kw), RolloutConfig(enabled=False),
                              TrainConfig(), tmp_path)  # fmt: skip
        (a,) = [c for c in cbs if isinstance(c, CollapseAlarm)]
        return a

    a = alarm(alarm_reference=str(ckpt))
    assert a.bands == reference_bands(probe.history[1:]) == {g: (0.15, 0.7), b: (0.1, 0.7)}  # step 0 left out
    assert alarm(alarm_reference=str(ckpt), alarm_reference_ratio=0.25).bands[g] == pytest.approx((0.075, 0.85))
    assert alarm().bands == {g: (pytest.approx(0.2), 0.8), b: (pytest.approx(0.2), 0.8)}  # no reference: [1 - t, t]
    with pytest.raises(RecipeConfigError, match=r"--probe\.alarm_reference: .*nope.ckpt' does not exist"):
        alarm(alarm_reference=str(tmp_path / "nope.ckpt"))
    with pytest.raises(RecipeConfigError, match=r"--probe\.alarm_reference_ratio: expected a number in \(0, 1\)"):
        alarm(alarm_reference=str(ckpt), alarm_reference_ratio=1.0)
    with pytest.raises(RecipeConfigError, match=r"--probe\.alarm_reference: .*no finite value of 'val/probe/x'"):
        alarm(alarm_reference=str(ckpt), alarm_monitors=["val/probe/x"])
    torch.save({"callbacks": {}}, tmp_path / "bare.ckpt")
    with pytest.raises(RecipeConfigError, match=r"--probe\.alarm_reference: expected one ViewRelianceProbe state"):
        alarm(alarm_reference=str(tmp_path / "bare.ckpt"))
    off = RecipeConfig(data=DataConfig(source="synthetic"), probe=ProbeConfig(alarm_reference=str(ckpt)))
    with pytest.raises(RecipeConfigError, match=r"--probe\.alarm_reference: sets the alarm's bands: enable"):
        validate_config(off)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["cpu_policy.yaml", "cpu_demo.yaml"])
def test_cpu_presets_train_a_few_steps(capsys, tmp_path, preset):
    """The testbed presets as they are, on tiny synthetic data, without rollouts (CI has no time for those)."""
    out = CLI(
        _recipe_main(),
        as_positional=False,
        args=[
            "--config", f"recipes/configs/{preset}", "--data.source", "synthetic", "--data.episodes_per_task", "6",
            "--data.cache_dir", str(tmp_path / "cache"), "--train.output_dir", str(tmp_path / "runs"),
            "--train.max_steps", "4", "--train.val_every_n_steps", "2", "--train.checkpoint_every_n_steps", "2",
            "--rollout.enabled", "false", "--probe.per_draw", "4", "--train.log_every_n_steps", "1",
        ],
    )  # fmt: skip
    capsys.readouterr()
    assert sorted(p.name for p in (Path(out["checkpoints"])).glob("step*.ckpt")) == [
        "step000002.ckpt",
        "step000004.ckpt",
    ]
    assert "val/probe/grad_share_third" in out["metrics"] and "train/loss" in Path(out["metrics_csv"]).read_text()


@pytest.mark.slow
def test_a_resumed_run_keeps_the_csv_rows_it_logged_before(capsys, tmp_path):
    """Lightning's CSV writer deletes metrics.csv when it starts; a run resumed in its own folder keeps its rows."""
    import csv

    def train(max_steps: int, *extra: str) -> Path:
        out = CLI(
            _recipe_main(),
            as_positional=False,
            args=[
                "--config", "recipes/configs/cpu_policy.yaml", "--data.source", "synthetic",
                "--data.episodes_per_task", "6", "--data.cache_dir", str(tmp_path / "cache"),
                "--train.output_dir", str(tmp_path / "runs"), "--train.max_steps", str(max_steps),
                "--train.val_every_n_steps", "2", "--train.checkpoint_every_n_steps", "2", "--rollout.enabled", "false",
                "--probe.enabled", "false", "--train.log_every_n_steps", "1", *extra,
            ],
        )  # fmt: skip
        capsys.readouterr()
        return Path(out["metrics_csv"])

    def rows(path: Path) -> list[tuple[int, str]]:
        with path.open(newline="") as fh:
            return [(int(r["step"]), r["train/loss"]) for r in csv.DictReader(fh) if r.get("train/loss")]

    first = rows(train(4))
    assert [s for s, _ in first] == [0, 1, 2, 3]
    resumed = rows(train(8, "--train.ckpt_path", "last"))
    assert [s for s, _ in resumed] == list(range(8))  # every step once: the first part's rows, then the new ones
    assert resumed[:4] == first


def test_generated_demos_read_episodes_per_task_even_when_the_cache_holds_more(tmp_path):
    from lightning_vrob.data import write_synthetic_libero_hdf5
    from lightning_vrob.recipe.build import build_datamodule
    from lightning_vrob.recipe.config import DataConfig, ModelConfig

    cached = write_synthetic_libero_hdf5(tmp_path / "pick_demo.hdf5", num_demos=3, length=10, image_size=16)
    model = ModelConfig(proprio_dim=0)
    for source, want in (("generate", 2), (str(cached), 3)):  # a user's own file is read whole
        dm = build_datamodule([cached], DataConfig(source=source, episodes_per_task=2, val_fraction=0.0), model, 0)
        dm.setup("fit")
        assert dm.dataset.num_episodes == want, source
    with pytest.raises(ValueError, match="max_episodes_per_file"):
        from lightning_vrob.data import MultiViewDataModule

        MultiViewDataModule(cached, max_episodes_per_file=-1)


@pytest.mark.sim
def test_rollout_official_variants_at_every_checkpoint_and_the_full_set_at_the_end(tmp_path):
    from lightning_vrob.callbacks import ClosedLoopEvalCallback
    from lightning_vrob.recipe import FastATConfig, ProbeConfig, RolloutConfig, TrainConfig, ViewSwapConfig
    from lightning_vrob.recipe.build import build_callbacks
    from lightning_vrob.sim.liberoplus_env import plan_liberoplus_variants

    rollout = RolloutConfig(enabled=True, suites=["libero_spatial"], tasks=[0], conditions=["clean"],
                            official_variants=2, official_final=True, official_axes=["camera", "noise"])  # fmt: skip
    cbs = build_callbacks(FastATConfig(), ViewSwapConfig(), ProbeConfig(enabled=False), rollout,
                          TrainConfig(max_steps=40, val_every_n_steps=10), tmp_path, eval_init_states=[30])  # fmt: skip
    every, final = [c for c in cbs if isinstance(c, ClosedLoopEvalCallback)]
    assert [s.condition for s in every.plan] == ["clean"] + ["liberoplus_camera"] * 2 + ["liberoplus_noise"] * 2
    assert every.official_plan["per_axis"] == 2 and final.official_plan["per_axis"] is None
    full = plan_liberoplus_variants("libero_spatial", [0], ["camera", "noise"])
    assert [s.variant for s in final.plan] == [t.name for t in full.tasks] and final.metrics_prefix.endswith("/final")
    assert final._every_n_steps == 40  # once, at the last step
