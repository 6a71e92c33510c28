"""``benchmarks/gpu_check.py``'s command line: each mode's defaults and the refused combinations (nothing is built)."""

import importlib.util
from pathlib import Path

import pytest


def _gpu_check():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"
    spec = importlib.util.spec_from_file_location("_vrob_gpu_check_cli", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cpu_full_defaults() -> None:
    a = _gpu_check().parse_args(["--cpu-full"])
    assert a.cpu_full and not a.tiny and a.device == "cpu"
    assert (a.batch_size, a.view_size, a.image_size) == (2, 224, 256)
    assert (a.steps, a.warmup, a.policy_batches, a.policy_repeats, a.policy_warmup) == (2, 1, [1, 2], 3, 1)
    assert a.threads is None and a.json is None


def test_cpu_full_overrides_and_other_modes_keep_their_defaults() -> None:
    gc = _gpu_check()
    a = gc.parse_args(["--cpu-full", "--steps", "3", "--warmup", "0", "--policy-batches", "1", "--threads", "1"])
    assert (a.steps, a.warmup, a.policy_batches, a.threads) == (3, 0, [1], 1)
    cuda = gc.parse_args([])
    assert (cuda.batch_size, cuda.steps, cuda.warmup, cuda.policy_batches, cuda.policy_warmup) == (
        32,
        10,
        2,
        [1, 8, 32],
        2,
    )
    assert cuda.device is None
    tiny = gc.parse_args(["--tiny"])
    assert (tiny.batch_size, tiny.view_size, tiny.image_size, tiny.steps, tiny.policy_batches) == (4, 64, 64, 2, [1, 4])


@pytest.mark.parametrize(
    "argv",
    [["--cpu-full", "--tiny"], ["--cpu-full", "--count-only"], ["--cpu-full", "--device", "cuda"]],
)
def test_cpu_full_refuses_conflicting_options(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as err:
        _gpu_check().parse_args(argv)
    assert err.value.code == 2
    assert "--cpu-full" in capsys.readouterr().err


def test_help_lists_the_cpu_full_mode(capsys) -> None:
    with pytest.raises(SystemExit) as err:
        _gpu_check().parse_args(["--cpu-full", "--help"])
    assert err.value.code == 0
    assert "--cpu-full" in capsys.readouterr().out
