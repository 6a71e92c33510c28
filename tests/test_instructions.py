"""The LIBERO instruction convention an evaluation hands the policy, and its check against the training data."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from lightning_vrob.sim.instructions import (
    check_instructions,
    libero_task_language,
    resolve_instruction_source,
    task_instruction,
)

# libero_spatial tasks 0 and 1 under both conventions (LIBERO's task.language and the BDDL :language)
TASKS = [
    (
        "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
        "pick the akita black bowl between the plate and the ramekin and place it on the plate",
    ),
    (
        "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
        "pick the akita black bowl next to the ramekin and place it on the plate",
    ),
]


def test_task_language_follows_libero_rule_and_drops_liberoplus_parameters() -> None:
    assert libero_task_language("KITCHEN_SCENE10_put_the_butter_at_the_back_in_the_top_drawer") == (
        "put the butter at the back in the top drawer"
    )
    name = TASKS[0][0]
    for suffix in ("_view_0_0_100_2_352_initstate_0", "_view_0_0_100_0_0_initstate_0_noise_14", "_add_3",
                   "_level2_sample1", "_table_4", "_light_7"):  # fmt: skip
        assert (
            libero_task_language(name + suffix)
            == "pick up the black bowl between the plate and the ramekin and place it on the plate"
        )
    # a language variant keeps its paraphrase under both conventions, as upstream's benchmark gives it
    assert task_instruction(name + "_language_3", "Grasp the dark bowl", "task_language") == "grasp the dark bowl"
    with pytest.raises(ValueError, match="task_name"):
        libero_task_language("")
    with pytest.raises(ValueError, match="source"):
        task_instruction(name, "x", "auto")


@pytest.mark.sim
def test_task_language_equals_libero_own_for_every_task() -> None:
    # measured against LIBERO's own benchmark objects (the installed package), not against a reading of its rule
    from lightning_vrob.sim.tasks import require_libero

    require_libero()
    from libero.libero import benchmark

    n = 0
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"):
        bench = benchmark.get_benchmark_dict()[suite]()
        for i in range(bench.get_num_tasks()):
            task = bench.get_task(i)
            assert libero_task_language(task.name) == task.language, (suite, i)
            n += 1
    assert n == 130


def _lerobot_with_instructions(root: Path, instructions: list[str]) -> Path:
    from lightning_vrob.data.synthetic.lerobot import task_instruction as toy
    from lightning_vrob.data.synthetic.lerobot import write_synthetic_lerobot_v3

    out = write_synthetic_lerobot_v3(root, num_episodes=2, length=10, image_size=8, num_tasks=len(instructions),
                                     codebase_version="v2.1", use_videos=False)  # fmt: skip
    for name in ("tasks.jsonl", "episodes.jsonl"):
        path = out / "meta" / name
        text = path.read_text()
        for i, ins in enumerate(instructions):
            text = text.replace(json.dumps(toy(i)), json.dumps(ins))
        path.write_text(text)
    return out


@pytest.mark.sim
def test_lerobot_dataset_picks_task_language_and_a_bddl_evaluation_is_refused(tmp_path: Path) -> None:
    from lightning_vrob.data import MultiViewDataModule
    from lightning_vrob.sim.rollout import EpisodeSpec, RolloutOptions

    libero = [libero_task_language(n) for n, _ in TASKS]
    root = _lerobot_with_instructions(tmp_path / "lr", libero)
    dm = MultiViewDataModule(root, batch_size=2, chunk_len=4, val_fraction=0.0)
    dm.setup("fit")
    assert dm.train_instructions == frozenset(libero)

    assert resolve_instruction_source("auto", dm.train_instructions, TASKS) == "task_language"
    assert resolve_instruction_source("auto", None, TASKS) == "bddl"
    assert resolve_instruction_source("auto", {TASKS[0][1]}, TASKS) == "bddl"

    evaluated = {("libero_spatial", i): task_instruction(n, lang, "bddl") for i, (n, lang) in enumerate(TASKS)}
    with pytest.raises(ValueError, match=r"nearest training instruction: 'pick up the black bowl between") as err:
        check_instructions(evaluated, dm.train_instructions, what="ClosedLoopEvalCallback", flag="instruction_check")
    assert "instruction_check='warn'" in str(err.value) and "('libero_spatial', 0)" in str(err.value)
    with pytest.warns(UserWarning, match="never had"):
        assert len(check_instructions(evaluated, dm.train_instructions, "warn")) == 2
    ok = {k: task_instruction(n, lang, "task_language") for k, (n, lang) in zip(evaluated, TASKS, strict=True)}
    assert check_instructions(ok, dm.train_instructions) == []

    # the runner's options do the same before any worker starts (LIBERO's task table, no env built)
    specs = [EpisodeSpec("libero_spatial", i, 30) for i in range(2)]
    assert RolloutOptions(train_instructions=dm.train_instructions).check_instructions(specs) == "task_language"
    with pytest.raises(ValueError, match="on_instruction_mismatch='warn'"):
        RolloutOptions(train_instructions=dm.train_instructions, instruction_source="bddl").check_instructions(specs)


def test_options_reject_bad_values() -> None:
    from lightning_vrob.sim.rollout import RolloutOptions

    with pytest.raises(ValueError, match="instruction_source: expected one of"):
        RolloutOptions(instruction_source="language")
    with pytest.raises(ValueError, match="on_instruction_mismatch"):
        RolloutOptions(on_instruction_mismatch="ignore")
    with pytest.raises(ValueError, match="train_instructions"):
        RolloutOptions(train_instructions="pick up the bowl")
    assert RolloutOptions().check_instructions([]) == "bddl"  # nothing to look up, today's convention


@pytest.mark.sim
def test_the_episode_env_hands_the_policy_the_chosen_instruction() -> None:
    from lightning_vrob.sim.rollout import EpisodeSpec
    from lightning_vrob.sim.rollout.env import ChunkedEpisodeEnv

    spec = EpisodeSpec("libero_spatial", 0, 30)
    env = ChunkedEpisodeEnv(image_size=32, instruction_source="task_language")
    try:
        _, info = env.reset(options={"spec": spec})
        assert info["instruction"] == libero_task_language(TASKS[0][0])
        assert env.sim_env.info.name == TASKS[0][0]
    finally:
        env.close()
    with pytest.raises(ValueError, match="instruction_source"):
        ChunkedEpisodeEnv(instruction_source="auto")  # resolved by the runner, never by a worker


@pytest.mark.sim
def test_callback_follows_the_training_data_and_refuses_the_other_convention(tmp_path: Path) -> None:
    import lightning as L
    from torch.utils.data import DataLoader

    from _toy import PooledLinearPolicy, PooledViewData
    from lightning_vrob.callbacks import ClosedLoopEvalCallback

    class Data(L.LightningDataModule):  # the training instructions of a LeRobot LIBERO dataset, toy batches
        train_instructions = frozenset(libero_task_language(n) for n, _ in TASKS)

        def train_dataloader(self):  # noqa: ANN202
            return DataLoader(PooledViewData(), batch_size=8)

        def val_dataloader(self):  # noqa: ANN202
            return DataLoader(PooledViewData(), batch_size=16)

    seen: list[Any] = []

    def runner(policy, specs, *, on_result=None, **kw):  # noqa: ANN001, ANN202
        seen.append(kw.get("instruction_source"))
        return [{"suite": s.suite, "task_id": s.task_id, "init_state": s.init_state, "condition": s.condition,
                 "success": True} for s in specs]  # fmt: skip

    def fit(**kw: Any) -> ClosedLoopEvalCallback:
        cb = ClosedLoopEvalCallback(["libero_spatial"], [0, 1], [30], ["clean"], runner=runner, progress_bar=False,
                                    plots=False, dirpath=tmp_path / "cl", **kw)  # fmt: skip
        trainer = L.Trainer(callbacks=[cb], max_epochs=1, limit_train_batches=1, limit_val_batches=1, logger=False,
                            enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                            num_sanity_val_steps=0, default_root_dir=tmp_path)  # fmt: skip
        trainer.fit(PooledLinearPolicy(("wrist",), lr=0.0), datamodule=Data())
        return cb

    fit()
    assert seen == ["task_language"]  # auto: LIBERO's task.language, what the data carries
    with pytest.raises(ValueError, match="ClosedLoopEvalCallback: 2 evaluated task.*instruction_check='warn'"):
        fit(instruction_source="bddl")
    with pytest.warns(UserWarning, match="never had"):
        fit(instruction_source="bddl", instruction_check="warn")
    assert seen[-1] is None  # bddl: the runner's default, nothing passed
    with pytest.raises(ValueError, match="instruction_check: expected 'raise' or 'warn'"):
        ClosedLoopEvalCallback(runner=runner, instruction_check="ignore")
