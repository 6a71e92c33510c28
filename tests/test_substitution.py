"""The substitution intervention (``swap_<view>``): the condition, the seeded bank of other tasks' demos, the
runner's batch edit, the callback building the bank from the training data, and a real simulator episode."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from _toy import PooledLinearPolicy, PooledViewData
from lightning_vrob.callbacks import ClosedLoopEvalCallback
from lightning_vrob.conditions import intervention_names, parse_condition
from lightning_vrob.data import MultiViewChunkDataset
from lightning_vrob.data.synthetic import write_synthetic_libero_suite
from lightning_vrob.sim.rollout import BankEpisode, EpisodeSpec, RolloutOptions, SubstitutionBank
from lightning_vrob.views import apply_intervention


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("demos")
    write_synthetic_libero_suite(d, num_tasks=3, num_demos=3, length=12, image_size=16, length_jitter=2,
                                 init_states=[0, 1, 2], benchmark_suite="libero_spatial")  # fmt: skip
    return d


def _episode(task: tuple[str, int], name: str, length: int = 4, value: int = 0) -> BankEpisode:
    frames = {v: np.full((length, 8, 8, 3), value + i, np.uint8) for i, v in enumerate(("third", "wrist"))}
    return BankEpisode(task, f"do {task[1]}", name, frames)


def test_swap_is_a_removal_kind_that_needs_its_substitute() -> None:
    c = parse_condition("swap_wrist")
    assert (c.kind, c.view, c.is_view_intervention) == ("swap", "wrist", True)
    assert intervention_names((6,), gray=True, swap=True)[4:6] == ("swap_third", "swap_wrist")
    views = {"third": torch.rand(2, 3, 8, 8), "wrist": torch.rand(2, 3, 8, 8)}
    out = apply_intervention(views, "swap_third", torch.ones(2, 3, 16, 16))  # resized to the view's size
    assert out["third"].shape == (2, 3, 8, 8) and torch.allclose(out["third"], torch.ones(2, 3, 8, 8))
    assert out["wrist"] is views["wrist"]
    with pytest.raises(ValueError, match="substitute: swap_third needs the replacement frames"):
        apply_intervention(views, "swap_third")
    with pytest.raises(ValueError, match=r"substitute: expected shape \(2, 3, H, W\)"):
        apply_intervention(views, "swap_third", torch.ones(3, 3, 8, 8))
    with pytest.raises(ValueError, match="substitute: only a swap_<view> condition takes one"):
        apply_intervention(views, "blackout_third", torch.ones(2, 3, 8, 8))


def test_bank_hands_each_episode_another_tasks_demo_the_same_every_time() -> None:
    eps = [_episode(("libero_spatial", t), f"t{t}/demo_{k}", length=3 + k, value=10 * t) for t in range(3)
           for k in range(2)]  # fmt: skip
    bank, again = SubstitutionBank(eps, seed=0), SubstitutionBank(list(reversed(eps)), seed=0)
    assert bank.fingerprint == again.fingerprint != SubstitutionBank(eps, seed=1).fingerprint
    specs = [EpisodeSpec("libero_spatial", t, i, c) for t in range(3) for i in (30, 31, 32)
             for c in ("swap_third", "swap_wrist")]  # fmt: skip
    for s in specs:
        chosen = bank.choose(s)
        assert chosen.task != (s.suite, s.task_id)  # never the episode's own task
        assert chosen is bank.choose(EpisodeSpec(s.suite, s.task_id, s.init_state, "swap_wrist"))  # same for both
        assert chosen.name == again.choose(s).name  # paired across runs: a function of the seed and the episode
    assert len({bank.choose(s).name for s in specs}) > 2  # episodes spread over the bank
    s = specs[0]
    ep = bank.choose(s)
    np.testing.assert_array_equal(bank.frame(s, "wrist", 1), ep.frames["wrist"][1])
    np.testing.assert_array_equal(bank.frame(s, "wrist", 99), ep.frames["wrist"][-1])  # after the demo: its last
    assert bank.choose(s, instruction=ep.instruction).instruction != ep.instruction  # an instruction is a task too
    with pytest.raises(ValueError, match="at least two tasks"):
        SubstitutionBank(eps[:2])
    with pytest.raises(ValueError, match="needs frames of both views"):
        SubstitutionBank([*eps, BankEpisode(("x", 0), "x", "x/demo_0", {"third": np.zeros((2, 8, 8, 3), np.uint8)})])
    with pytest.raises(ValueError, match=r"no demo of a task other than \('libero_spatial', 1\)"):
        SubstitutionBank(eps[:4]).choose(EpisodeSpec("libero_spatial", 1, 0), instruction="do 0")
    with pytest.raises(ValueError, match="view: expected one of"):
        bank.frame(s, "left", 0)
    with pytest.raises(ValueError, match="substitution_bank: condition 'swap_third'"):
        RolloutOptions().check_substitutions([s])
    with pytest.raises(ValueError, match="substitution_bank: expected a SubstitutionBank, got dict"):
        RolloutOptions(substitution_bank={})


def test_bank_from_a_dataset_reads_upright_frames_as_stored(demos: Path) -> None:
    ds = MultiViewChunkDataset(demos, image_size=8)  # the training views are resized; the bank keeps what is stored
    bank = SubstitutionBank.from_dataset(ds, per_task=2, seed=3)
    assert len(bank.episodes) == 6 and {e.task for e in bank.episodes} == {("libero_spatial", t) for t in range(3)}
    assert SubstitutionBank.from_dataset(ds, per_task=2, seed=3).fingerprint == bank.fingerprint
    ep = bank.episodes[0]
    assert ep.frames is None and not bank._loaded  # read when a substitute is first needed, not when built
    frames = bank._frames_of(ep)
    g = next(g for g, info in zip(ds.episode_ids, ds.episodes, strict=True) if ep.name.endswith("/" + info.key)
             and (info.benchmark_suite, info.benchmark_task_id) == ep.task)  # fmt: skip
    si, e = ds._ep_src[g]
    raw = ds.sources[si].read_frame(e, 5)
    assert frames["third"].shape[1:] == (16, 16, 3) and ep.length == ds.all_episodes[g].length
    # LIBERO stores frames upside down: the bank holds them upright, as the simulator renders them
    np.testing.assert_array_equal(frames["wrist"][5], raw["wrist"][::-1, ::-1])
    with pytest.raises(ValueError, match="per_task: expected an int >= 1"):
        SubstitutionBank.from_dataset(ds, per_task=0)


def test_lazy_demos_are_read_on_use_and_only_a_few_kept() -> None:
    reads: list[str] = []

    def loader(name: str, value: int):
        def load():
            reads.append(name)
            return {v: np.full((5, 4, 4, 3), value, np.uint8) for v in ("third", "wrist")}

        return load

    eps = [BankEpisode(("s", t), f"do {t}", f"t{t}", load=loader(f"t{t}", t), length=5) for t in range(12)]
    bank = SubstitutionBank(eps)
    specs = [EpisodeSpec("s", 99, i) for i in range(60)]
    for spec in specs:
        assert bank.frame(spec, "third", 2)[0, 0, 0] == int(bank.choose(spec).name[1:])
    assert len(bank._loaded) <= 8 and len(reads) >= 12  # every demo read when used, at most 8 held at once
    n = len(reads)
    bank.frame(specs[-1], "wrist", 0)  # the last one used is still held: no second read
    assert len(reads) == n
    bad = BankEpisode(("s", 0), "x", "bad", load=lambda: {"third": np.zeros((3, 4, 4, 3), np.uint8)}, length=3)
    with pytest.raises(ValueError, match="'bad' needs frames of both views"):
        SubstitutionBank([bad, eps[1]])._frames_of(bad)
    with pytest.raises(ValueError, match="needs its frames or a load"):
        BankEpisode(("s", 0), "x", "none")


def test_runner_batch_edit_replaces_only_the_swapped_rows() -> None:
    from lightning_vrob.sim.rollout.runner import _apply_interventions

    eps = [_episode(("libero_spatial", t), f"t{t}/demo_0", value=50 * t) for t in range(2)]
    bank = SubstitutionBank(eps)
    rows = [SimpleNamespace(spec=EpisodeSpec("libero_spatial", 0, 30, c), steps=8, instruction="do 0")
            for c in ("swap_third", "clean", "swap_wrist")]  # fmt: skip
    views = {"third": torch.rand(3, 3, 16, 16), "wrist": torch.rand(3, 3, 16, 16)}
    out = _apply_interventions(views, rows, bank)
    sub = torch.full((3, 16, 16), 50 / 255)  # task 1's demo, the only other task: third = value, wrist = value + 1
    assert torch.allclose(out["third"][0], sub) and torch.equal(out["wrist"][0], views["wrist"][0])
    assert torch.equal(out["third"][1], views["third"][1]) and torch.equal(out["wrist"][1], views["wrist"][1])
    assert torch.allclose(out["wrist"][2], torch.full((3, 16, 16), 51 / 255))


def _runner(policy: Any, specs: list[Any], *, substitution_bank: Any = None, **kw: Any) -> list[dict[str, Any]]:
    assert isinstance(substitution_bank, SubstitutionBank)
    return [{"suite": s.suite, "task_id": s.task_id, "init_state": s.init_state, "condition": s.condition,
             "seed": s.seed, "success": s.condition != "swap_wrist", "steps": 1} for s in specs]  # fmt: skip


def test_callback_builds_the_bank_from_the_training_data(demos: Path, tmp_path: Path) -> None:
    from lightning_vrob.data import MultiViewDataModule

    class Data(MultiViewDataModule):  # the synthetic demos as training data, the toy policy's loaders
        def train_dataloader(self) -> DataLoader:
            return DataLoader(PooledViewData(), batch_size=8)

        def val_dataloader(self) -> DataLoader:
            return DataLoader(PooledViewData(), batch_size=16)

    dm = Data(demos, batch_size=2, val_fraction=0.0, num_workers=0)
    conds = ["clean", "swap_third", "swap_wrist"]
    cb = ClosedLoopEvalCallback(["libero_spatial"], [0, 1], [30], conds, runner=_runner, dirpath=tmp_path / "cl",
                                progress_bar=False, plots=False, instruction_check="warn")  # fmt: skip
    trainer = L.Trainer(callbacks=[cb], max_epochs=1, limit_train_batches=1, limit_val_batches=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, default_root_dir=tmp_path)  # fmt: skip
    with pytest.warns(UserWarning):  # the toy tasks' instructions are not LIBERO's
        trainer.fit(PooledLinearPolicy(("wrist",), lr=0.0), datamodule=dm)
    assert cb.last is not None and cb.last.rates["swap_wrist"] == 0.0 and cb.last.rates["swap_third"] == 1.0
    desc = json.loads((tmp_path / "cl" / "epoch=0-step=1" / "substitution.json").read_text())
    assert sorted(desc["demos"]) == ["libero_spatial/0", "libero_spatial/1", "libero_spatial/2"]
    assert all(len(v) == 2 for v in desc["demos"].values()) and desc["seed"] == 0

    bare = ClosedLoopEvalCallback(["libero_spatial"], [0], [30], conds, runner=_runner, progress_bar=False,
                                  plots=False)  # fmt: skip
    trainer = L.Trainer(callbacks=[bare], max_epochs=1, limit_train_batches=1, limit_val_batches=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, default_root_dir=tmp_path)  # fmt: skip
    data = PooledViewData()
    with pytest.raises(ValueError, match="substitution_bank: condition 'swap_third' needs frames of other tasks"):
        trainer.fit(PooledLinearPolicy(), DataLoader(data, batch_size=8), DataLoader(data, batch_size=8))


class _Recorder:
    """A policy that stands still and keeps the wrist view of every call."""

    def __init__(self) -> None:
        self.seen: list[torch.Tensor] = []

    def predict_action_chunk(self, views: dict[str, torch.Tensor], instruction: list[str], proprio: Any = None):
        self.seen.append(views["wrist"].clone())
        return torch.zeros(len(instruction), 8, 7)


@pytest.mark.sim
def test_a_real_episode_sees_the_other_tasks_demo_frame_at_each_call() -> None:
    from lightning_vrob.sim.rollout import run_episodes

    length = 40
    eps = [BankEpisode(("libero_spatial", t), f"task {t}", f"t{t}/demo_0",
                       {v: np.stack([np.full((64, 64, 3), 3 * k + t, np.uint8) for k in range(length)])
                        for v in ("third", "wrist")}) for t in (0, 1)]  # fmt: skip
    policy = _Recorder()
    (res,) = run_episodes(policy, [EpisodeSpec("libero_spatial", 0, 30, "swap_wrist")], num_workers=1, max_steps=24,
                          image_size=32, substitution_bank=SubstitutionBank(eps))  # fmt: skip
    assert not res.error and res.steps == 24 and len(policy.seen) == 3
    for call, seen in enumerate(policy.seen):  # after 0, 8, 16 steps: task 1's demo frames 0, 8, 16, resized
        assert seen.shape == (1, 3, 32, 32)
        assert torch.allclose(seen, torch.full_like(seen, (3 * 8 * call + 1) / 255), atol=1e-6), call
