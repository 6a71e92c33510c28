"""The recipe CLIs: --help documents every option, and every preset YAML parses to the paper's values."""

import importlib.util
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


def test_presets_parse_with_paper_values(capsys):
    assert len(PRESETS) >= 14
    main = _recipe_main()
    cfgs = {p.stem: _print_config(capsys, main, "--config", str(p)) for p in PRESETS}
    assert cfgs["sft"]["train"]["max_steps"] == 30000 and not cfgs["sft"]["at"]["enabled"]
    at = cfgs["direct_at"]["at"]
    assert at["enabled"] and at["norm"] == "linf" and at["eps"] == pytest.approx(1 / 255) and at["prob"] == 1.0
    assert cfgs["sft_init"]["train"]["max_steps"] == 3750
    both = cfgs["sft_at_swap"]
    assert both["at"]["prob"] == 0.75 and both["swap"]["prob"] == 0.25 and both["swap"]["exclusive_with_at"]
    assert both["train"]["max_steps"] == 10000 and both["train"]["init_from"].endswith("sft_init/checkpoints/last.ckpt")
    assert cfgs["sft_at_dropout"]["swap"]["mode"] == "dropout"
    assert cfgs["at_third_only"]["at"]["views"] == "third" and cfgs["at_third_only"]["at"]["eps"] == pytest.approx(
        2 / 255
    )
    assert cfgs["at_l2_eps1"]["at"]["norm"] == "l2" and cfgs["at_l2_eps1"]["at"]["eps"] == 1.0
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
    assert cfgs["cpu_demo"]["model"]["backbone"] == "tiny-qwen3.5"


def test_bad_option_value_is_reported(capsys):
    with pytest.raises(SystemExit) as exc:
        CLI(_recipe_main(), as_positional=False, args=["--at.norm", "l1", "--print_config"])
    assert exc.value.code == 2 and "at.norm" in capsys.readouterr().err
