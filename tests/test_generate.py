"""Held-out generation: which benchmark init states demos start from, recorded in the data, and the recipe's plan."""

import json

import h5py
import pytest

from lightning_vrob.data.generate import _candidate_init_states, generate_task
from lightning_vrob.recipe import DataConfig, RolloutConfig
from lightning_vrob.recipe.build import RecipeConfigError, heldout_init_states, plan_data


def test_candidates_follow_the_order_and_skip_the_excluded():
    assert _candidate_init_states(None, [1, 3], 5) == [0, 2, 4]
    assert _candidate_init_states([4, 2, 4, 0], [0], 5) == [4, 2]
    with pytest.raises(ValueError, match=r"init_states: \[7\] out of range \(the task has 5 init states\)"):
        _candidate_init_states([1, 7], [], 5)


def test_heldout_init_states_are_the_ones_no_demo_used():
    used = {("libero_spatial", 0): [0, 1, 2], ("libero_spatial", 1): [0, 1, 3], ("libero_object", 0): [5]}
    r = RolloutConfig(enabled=True, suites=["libero_spatial"], tasks=[0, 1])
    free = heldout_init_states(r, used)
    assert free[:3] == [4, 5, 6] and len(free) == 46 and not {0, 1, 2, 3} & set(free)
    assert heldout_init_states(RolloutConfig(enabled=True, init_states=[30, 31]), used) == [30, 31]
    everything = {("libero_spatial", 0): list(range(50))}
    with pytest.raises(RecipeConfigError, match="--rollout.init_states: every benchmark init state was used"):
        heldout_init_states(RolloutConfig(enabled=True, suites=["libero_spatial"], tasks=[0]), everything)


def test_generation_plan_keeps_explicit_eval_states_out_of_the_demos(tmp_path):
    data = DataConfig(source="generate", suites=["libero_spatial", "libero_goal"], cache_dir=str(tmp_path))
    rollout = RolloutConfig(enabled=True, suites=["libero_spatial"], init_states=[30, 31])
    jobs = {j["suite"]: j for j in plan_data(data, rollout, seed=0).generate}
    assert jobs["libero_spatial"]["exclude_init_states"] == [30, 31]
    assert jobs["libero_goal"]["exclude_init_states"] == []  # not evaluated: nothing to hold out
    noisy = plan_data(DataConfig(source="generate", suites=["libero_spatial"], action_noise=0.1), rollout, 0)
    assert noisy.generate[0]["action_noise"] == 0.1 and "dart0.1" in str(noisy.generate[0]["out_dir"])


def test_cli_options_are_generate_demos_arguments(monkeypatch, capsys):
    # every option's dest names the generate_demos argument it sets; init-state specs become id lists
    from lightning_vrob.data import generate

    calls = []
    monkeypatch.setattr(generate, "generate_demos", lambda *args, **kwargs: calls.append((args, kwargs)) or [])
    argv = ["--out", "d", "--tasks", "0,2", "--no-progress", "--init-states", "0-3", "--exclude-init-states", "1"]
    assert generate.main(argv) == 0
    assert calls == [
        (
            (),
            {
                "suite": "libero_object",
                "tasks": "0,2",
                "episodes_per_task": 5,
                "image_size": 128,
                "out_dir": "d",
                "max_attempts": None,
                "workers": 1,
                "seed": 0,
                "compression": "lzf",
                "retry_failed": False,
                "show_progress": False,
                "init_states": [0, 1, 2, 3],
                "exclude_init_states": [1],
                "action_noise": 0.0,
                "mesh_detail": "full",
            },
        )
    ]
    generate.main(["--out", "d", "--mesh-detail", "1000"])
    assert calls[-1][1]["mesh_detail"] == 1000
    generate.main(["--out", "d"])
    assert (calls[-1][1]["init_states"], calls[-1][1]["exclude_init_states"], calls[-1][1]["show_progress"]) == (
        None,
        (),
        True,
    )
    with pytest.raises(ValueError, match="--init-states: expected ids like"):
        generate.main(["--out", "d", "--init-states", "a-b"])
    assert "kept 0 demos of 0 wanted" in capsys.readouterr().out  # the report of what (nothing) came back


@pytest.mark.sim
@pytest.mark.slow
def test_generated_demos_record_their_init_states_and_skip_the_excluded(tmp_path):
    rep = generate_task("libero_object", 0, 1, tmp_path, image_size=32, init_states=[0, 1], exclude_init_states=[0])
    assert rep.kept == 1 and rep.init_states == [1]
    with h5py.File(rep.path, "r") as f:
        assert int(f["data/demo_0"].attrs["init_state_index"]) == 1
        gen = json.loads(f["data"].attrs["lightning_vrob_generator"])
        assert (gen["suite"], gen["task_id"]) == ("libero_object", 0)


def test_report_says_when_the_cache_holds_more_than_a_run_reads():
    from lightning_vrob.data.generate import TaskReport, format_report

    reports = [TaskReport("libero_spatial", 0, "a", kept=5), TaskReport("libero_spatial", 1, "b", kept=3)]
    text = format_report(reports, episodes_per_task=3)
    assert "kept 8 demos of 6 wanted (the cache holds more" in text and "reads the first 3 per task" in text
    assert "cache holds more" not in format_report(reports[1:], episodes_per_task=3)
