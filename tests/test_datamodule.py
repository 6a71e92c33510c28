"""MultiViewDataModule: episode split, loaders with 0 and 2 workers, statistics in checkpoints."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from torch import nn

from lightning_vrob.batch import validate_batch
from lightning_vrob.data import (
    ActionStats,
    MultiViewDataModule,
    split_episodes,
    write_synthetic_lerobot_v3,
    write_synthetic_libero_hdf5,
    write_synthetic_libero_suite,
)
from lightning_vrob.data.augment import random_shift
from lightning_vrob.data.sampling import ResumableDataLoader, ResumableShuffleSampler
from lightning_vrob.data.synthetic import task_file_name


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("dm_suite")
    write_synthetic_libero_suite(d, num_tasks=3, num_demos=4, length=10, image_size=16, length_jitter=2)
    return d


def test_split_is_by_episode_deterministic_and_stratified(suite: Path) -> None:
    dm = MultiViewDataModule(suite, batch_size=4, val_fraction=0.25, seed=3)
    dm.setup("fit")
    train, val = dm.train_dataset.episode_ids, dm.val_dataset.episode_ids
    assert len(val) == 3 and not set(train) & set(val) and sorted(train + val) == list(range(12))
    assert len({dm.dataset.all_episodes[g].task for g in val}) == 3  # one episode per task
    again = MultiViewDataModule(suite, val_fraction=0.25, seed=3)
    again.setup()
    assert again.val_dataset.episode_ids == val
    frames = {dm.val_dataset.locate(i)[0] for i in range(len(dm.val_dataset))}
    assert frames == set(val)
    assert dm.train_dataset.action_stats is dm.val_dataset.action_stats  # stats over the whole dataset
    assert split_episodes(dm.dataset.all_episodes, 0.0) == (list(range(12)), [])
    none = MultiViewDataModule(suite, val_fraction=0.0)
    none.setup()
    assert none.val_dataloader() == []


@pytest.mark.parametrize("num_workers", [0, 2])
def test_loaders_yield_contract_batches(suite: Path, num_workers: int) -> None:
    dm = MultiViewDataModule(suite, batch_size=5, num_workers=num_workers, chunk_len=6, image_size=12, val_fraction=0.2)
    dm.setup("fit")
    seen = 0
    for batch in dm.train_dataloader():
        b = validate_batch(batch, chunk_len=6, action_dim=7, proprio_dim=8)
        assert batch["views"]["third"].shape[-2:] == (12, 12)
        seen += b
    assert seen == len(dm.train_dataset)
    val = next(iter(dm.val_dataloader()))
    validate_batch(val, chunk_len=6, action_dim=7, proprio_dim=8)
    [probe] = dm.probe_batches(6, draws=1, seed=0)
    validate_batch(probe, chunk_len=6, action_dim=7, proprio_dim=8)


def test_lerobot_videos_with_two_workers(tmp_path: Path) -> None:
    root = write_synthetic_lerobot_v3(tmp_path / "lr", num_episodes=3, length=8, image_size=16, episodes_per_file=2)
    dm = MultiViewDataModule(root, batch_size=4, num_workers=2, val_fraction=0.34)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    assert sum(len(b["instruction"]) for b in batches) == len(dm.train_dataset)
    for b in batches:
        validate_batch(b, chunk_len=8, action_dim=7, proprio_dim=8)


def test_arguments_are_validated(suite: Path) -> None:
    with pytest.raises(ValueError, match="batch_size"):
        MultiViewDataModule(suite, batch_size=0)
    with pytest.raises(ValueError, match="num_workers"):
        MultiViewDataModule(suite, num_workers=-1)
    with pytest.raises(ValueError, match="val_fraction"):
        MultiViewDataModule(suite, val_fraction=1.0)
    with pytest.raises(ValueError, match="normalization"):
        MultiViewDataModule(suite, normalization="q99")
    with pytest.raises(RuntimeError, match="call setup"):
        _ = MultiViewDataModule(suite).action_stats
    assert getattr(MultiViewDataModule(suite), "action_stats", None) is None  # also an AttributeError


class _TinyPolicy(pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(2 * 3 + 8, 8 * 7)

    def action_loss(self, batch: dict) -> torch.Tensor:
        feats = torch.cat([batch["views"][v].mean((2, 3)) for v in ("third", "wrist")] + [batch["proprio"]], 1)
        return (self.net(feats).view(-1, 8, 7) - batch["actions"]).abs().mean()

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return self.action_loss(batch)

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self.log("val/loss", self.action_loss(batch), batch_size=len(batch["instruction"]))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.01)


@pytest.mark.filterwarnings("ignore:You're resuming from a checkpoint that ended before the epoch ended")
def test_stats_travel_with_the_checkpoint(suite: Path, tmp_path: Path) -> None:
    dm = MultiViewDataModule(suite, batch_size=4, val_fraction=0.25, normalization="mean_std", cache_in_memory=True)
    kw = {
        "limit_val_batches": 1,
        "logger": False,
        "enable_checkpointing": False,
        "enable_progress_bar": False,
        "enable_model_summary": False,
        "num_sanity_val_steps": 0,
        "default_root_dir": tmp_path,
        "accelerator": "cpu",
    }
    trainer = pl.Trainer(max_steps=2, **kw)
    trainer.fit(_TinyPolicy(), datamodule=dm)
    ckpt = tmp_path / "last.ckpt"
    trainer.save_checkpoint(ckpt)
    state = torch.load(ckpt, weights_only=True)["MultiViewDataModule"]  # plain types only
    assert ActionStats.from_dict(state["action_stats"]) == dm.action_stats
    assert state["val_episodes"] == dm.val_dataset.episode_ids

    # resuming restores the statistics into a datamodule built with other settings
    resumed = MultiViewDataModule(suite, batch_size=4, val_fraction=0.25, normalization="bounds_q99")
    pl.Trainer(max_steps=3, **kw).fit(_TinyPolicy(), datamodule=resumed, ckpt_path=ckpt)
    assert resumed.action_stats == dm.action_stats

    # load_state_dict works before or after setup
    fresh = MultiViewDataModule(suite, normalization="bounds_q99")
    fresh.load_state_dict(state)
    fresh.setup()
    assert fresh.action_stats == dm.action_stats and fresh.proprio_stats == dm.proprio_stats
    late = MultiViewDataModule(suite)
    late.setup()
    assert late.action_stats.mode == "bounds_q99"
    late.load_state_dict(state)
    assert late.train_dataset.action_stats.mode == "mean_std"
    torch.testing.assert_close(late.train_dataset[0]["actions"], dm.dataset[0]["actions"])


def test_train_init_states_come_from_the_generator_attributes(tmp_path: Path) -> None:
    d = tmp_path / "gen"
    write_synthetic_libero_suite(
        d, num_tasks=2, num_demos=4, length=6, image_size=8, init_states=[3, 5, 7, 9], benchmark_suite="libero_spatial"
    )
    dm = MultiViewDataModule(d, batch_size=2, val_fraction=0.25, seed=1)
    dm.setup("fit")
    train = [dm.dataset.all_episodes[g] for g in dm.train_dataset.episode_ids]
    val = [dm.dataset.all_episodes[g] for g in dm.val_dataset.episode_ids]
    task_of = {str(d / task_file_name(t)): t for t in range(2)}
    expected = {("libero_spatial", task_of[ep.path], ep.init_state) for ep in train}
    assert dm.train_init_states == frozenset(expected)
    assert len(dm.train_init_states) == 6
    assert {ep.init_state for ep in train + val} == {3, 5, 7, 9}
    assert not {ep.start for ep in val} & dm.train_init_states  # validation demos are not in the training set
    first = dm.dataset.all_episodes[0]  # files sorted by name: task 1 ("green") comes first
    assert (first.key, first.init_state, first.benchmark_suite, first.benchmark_task_id) == (
        "demo_0",
        3,
        "libero_spatial",
        1,
    )


def test_train_init_states_is_none_without_the_attributes(suite: Path, tmp_path: Path) -> None:
    dm = MultiViewDataModule(suite, val_fraction=0.25)
    with pytest.raises(RuntimeError, match="call setup"):
        _ = dm.train_init_states
    dm.setup()
    assert dm.dataset.all_episodes[0].init_state is None and dm.dataset.all_episodes[0].start is None
    assert dm.train_init_states is None
    # one generated file beside one LIBERO file: the training set does not say where every episode started
    mixed = tmp_path / "mixed"
    write_synthetic_libero_hdf5(mixed / "a_demo.hdf5", 2, 6, 8, init_states=[0, 1], benchmark=("libero_object", 4))
    write_synthetic_libero_hdf5(mixed / "b_demo.hdf5", 2, 6, 8, task_id=1)
    dm = MultiViewDataModule(mixed, val_fraction=0.0)
    dm.setup()
    assert dm.dataset.all_episodes[0].start == ("libero_object", 4, 0)
    assert dm.train_init_states is None


def test_bad_generator_attributes_raise(tmp_path: Path) -> None:
    import h5py

    from lightning_vrob.data import DataFormatError

    p = write_synthetic_libero_hdf5(tmp_path / "x_demo.hdf5", 1, 4, 8, init_states=[0], benchmark=("libero_goal", 1))
    with h5py.File(p, "a") as f:
        f["data"].attrs["lightning_vrob_generator"] = "{not json"
    with pytest.raises(DataFormatError, match="lightning_vrob_generator"):
        MultiViewDataModule(p).setup()
    with h5py.File(p, "a") as f:
        f["data"].attrs["lightning_vrob_generator"] = '{"suite": "libero_goal", "task_id": 1}'
        f["data/demo_0"].attrs["init_state_index"] = 1.5
    with pytest.raises(DataFormatError, match="init_state_index"):
        MultiViewDataModule(p).setup()


# ----------------------------------------------------------------------------------------------- random shift
def test_random_shift_moves_pixels_within_the_padded_image() -> None:
    x = torch.rand(5, 3, 12, 10, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(7)
    replay = torch.Generator().manual_seed(7)
    y = random_shift(x, 3, g)
    assert y.shape == x.shape and y.dtype == x.dtype
    assert x.min() <= y.min() and y.max() <= x.max()
    shifts = torch.randint(0, 7, (5, 2), generator=replay)
    padded = torch.nn.functional.pad(x, (3, 3, 3, 3), mode="replicate")
    for i, (dy, dx) in enumerate(shifts.tolist()):
        assert torch.equal(y[i], padded[i, :, dy : dy + 12, dx : dx + 10])
    assert len({tuple(s) for s in shifts.tolist()}) > 1  # independent per sample
    assert random_shift(x, 0, g) is x
    with pytest.raises(ValueError, match="pad"):
        random_shift(x, -1, g)
    with pytest.raises(ValueError, match="images"):
        random_shift(x[0], 2, g)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "4"])
def test_random_shift_argument_is_validated(suite: Path, bad: object) -> None:
    with pytest.raises(ValueError, match="random_shift"):
        MultiViewDataModule(suite, random_shift=bad)


@pytest.mark.parametrize("bad", [0, True, 2.0])
def test_val_batch_size_is_validated(suite: Path, bad: object) -> None:
    with pytest.raises(ValueError, match="val_batch_size: expected an int >= 1 or None"):
        MultiViewDataModule(suite, val_batch_size=bad)


class _RecordingPolicy(_TinyPolicy):
    """Records the views of every training and validation batch; draws ``global_draws`` global random numbers
    per step (as an attack would)."""

    def __init__(self, global_draws: int = 0) -> None:
        super().__init__()
        self.global_draws = global_draws
        self.seen: dict[str, list[dict]] = {"train": [], "val": []}

    def _record(self, split: str, batch: dict) -> None:
        keys = list(zip(batch["episode_index"].tolist(), batch["frame_index"].tolist(), strict=True))
        self.seen[split].append({"keys": keys, "views": {v: x.clone() for v, x in batch["views"].items()}})

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        self._record("train", batch)
        torch.rand(self.global_draws)
        return self.action_loss(batch)

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._record("val", batch)


def _fit_recording(
    suite: Path, root: Path, global_draws: int, max_steps: int
) -> tuple[_RecordingPolicy, MultiViewDataModule]:
    pl.seed_everything(0, verbose=False)
    dm = MultiViewDataModule(suite, batch_size=4, val_fraction=0.25, cache_in_memory=True, random_shift=2, seed=5)
    policy = _RecordingPolicy(global_draws)
    trainer = pl.Trainer(
        max_steps=max_steps,
        val_check_interval=3,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=1,
        default_root_dir=root,
        accelerator="cpu",
    )
    trainer.fit(policy, datamodule=dm)
    return policy, dm


def test_random_shift_only_in_training_and_the_same_across_runs(suite: Path, tmp_path: Path) -> None:
    steps = 6
    a, dm = _fit_recording(suite, tmp_path / "a", global_draws=0, max_steps=steps)
    b, _ = _fit_recording(suite, tmp_path / "b", global_draws=1000, max_steps=steps)
    raw = {}
    for i in range(len(dm.dataset)):
        item = dm.dataset[i]
        raw[(item["episode_index"], item["frame_index"])] = item["views"]
    assert len(a.seen["train"]) == steps and a.seen["val"]

    def stacked(rec: dict, v: str) -> torch.Tensor:
        return torch.stack([raw[k][v] for k in rec["keys"]])

    moved = 0
    for ra, rb in zip(a.seen["train"], b.seen["train"], strict=True):
        assert ra["keys"] == rb["keys"]
        for v in ("third", "wrist"):
            assert torch.equal(ra["views"][v], rb["views"][v])  # global RNG use does not change the augmentation
            assert ra["views"][v].shape == stacked(ra, v).shape
            moved += int(not torch.equal(ra["views"][v], stacked(ra, v)))
    assert moved >= 2 * steps - 1  # training views are shifted (a batch left unshifted by chance is rare)
    for rec in a.seen["val"]:  # sanity check and mid-training validation: never shifted
        for v in ("third", "wrist"):
            assert torch.equal(rec["views"][v], stacked(rec, v))
    for probe in dm.probe_batches(6, draws=2, seed=0):
        keys = list(zip(probe["episode_index"].tolist(), probe["frame_index"].tolist(), strict=True))
        for v in ("third", "wrist"):
            assert torch.equal(probe["views"][v], torch.stack([raw[k][v] for k in keys]))
    # the generator's state travels with the checkpoint
    state = dm.state_dict()
    fresh = MultiViewDataModule(suite, random_shift=2, seed=5)
    assert not torch.equal(fresh.state_dict()["random_shift_rng"], state["random_shift_rng"])
    fresh.load_state_dict(state)
    assert torch.equal(fresh.state_dict()["random_shift_rng"], state["random_shift_rng"])


# ----------------------------------------------------------------------------------------------- data order / resume
def test_resumable_sampler_order_depends_on_seed_and_epoch_only() -> None:
    s = ResumableShuffleSampler(10, seed=4)
    torch.manual_seed(0)
    first = list(s)
    torch.rand(100)  # global RNG use does not change the order
    assert first == ResumableShuffleSampler(10, seed=4).permutation(0).tolist() and sorted(first) == list(range(10))
    second = list(s)  # a second pass without set_epoch is the next epoch (a new order, as shuffle=True gives)
    assert s.epoch == 1 and second == s.permutation(1).tolist() and second != first
    s.set_epoch(5)
    assert list(s) == s.permutation(5).tolist() and len(s) == 10
    assert list(ResumableShuffleSampler(10, seed=5)) != first

    # consumed samples + state_dict: a new sampler resumes after them, in the same epoch
    s.set_epoch(2)
    it = iter(s)
    s.advance(4)
    state = s.state_dict()
    assert state == {"epoch": 2, "consumed": 4, "num_samples": 10, "seed": 4}
    resumed = ResumableShuffleSampler(10, seed=4)
    resumed.load_state_dict(state)
    resumed.set_epoch(2)  # Lightning calls set_epoch with the restored epoch: the position is kept
    assert list(resumed) == list(it)[4:] == s.permutation(2).tolist()[4:]
    resumed.set_epoch(3)
    assert list(resumed) == s.permutation(3).tolist()
    # a finished epoch resumes at the next one; a state of another dataset restarts its epoch (warned)
    done = ResumableShuffleSampler(10, seed=4, epoch_samples=8)
    done.load_state_dict({"epoch": 1, "consumed": 8, "num_samples": 10, "seed": 4})
    assert (done.epoch, done.consumed) == (2, 0)
    other = ResumableShuffleSampler(12, seed=4)
    with pytest.warns(UserWarning, match="12 samples"):
        other.load_state_dict(state)
    assert (other.epoch, other.consumed) == (2, 0)
    other.load_state_dict({})  # old checkpoints without a state: epoch 0 from its start
    assert (other.epoch, other.consumed) == (0, 0)
    for kw, match in (
        ({"num_samples": 0}, "num_samples"),
        ({"epoch": -1}, "epoch"),
        ({"epoch_samples": 11}, "epoch_samples"),
    ):
        with pytest.raises(ValueError, match=match):
            ResumableShuffleSampler(**{"num_samples": 10, **kw})


def _fit_recipe(data: Path, root: Path, max_steps: int, workers: int, ckpt: Path | None = None, save_every: int = 0):
    """The recipe's datamodule (shuffled, random shift) and module (CNN backbone, OFT head), Fast-AT + View Swap."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    from lightning_vrob.callbacks import FastATCallback, ViewSwapCallback
    from lightning_vrob.module import MultiViewVLAModule

    pl.seed_everything(0, verbose=False)
    dm = MultiViewDataModule(
        data, batch_size=4, val_fraction=0.2, chunk_len=4, cache_in_memory=True, random_shift=2, num_workers=workers
    )
    module = MultiViewVLAModule(
        backbone="cnn", chunk_len=4, image_size=16, hidden_size=32, head_mlp_dim=32, warmup_steps=2
    )
    fast_at, swap = FastATCallback(eps=4 / 255, ramp_steps=0, prob=0.5), ViewSwapCallback(prob=0.5)
    callbacks: list = [fast_at, swap]
    if save_every:
        callbacks.append(
            ModelCheckpoint(dirpath=root, every_n_train_steps=save_every, save_top_k=-1, filename="{step}")
        )
    trainer = pl.Trainer(
        max_steps=max_steps,
        callbacks=callbacks,
        val_check_interval=5,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=bool(save_every),
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
        default_root_dir=root,
    )
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
    assert fast_at.state_dict()["batches_seen"] == swap.state_dict()["batches_seen"] == max_steps
    return {k: v.detach().clone() for k, v in module.state_dict().items()}, trainer


@pytest.mark.parametrize("num_workers", [0, 2])
def test_mid_epoch_resume_equals_the_uninterrupted_run(tmp_path: Path, num_workers: int) -> None:
    data = tmp_path / "data"
    write_synthetic_libero_suite(data, num_tasks=2, num_demos=3, length=10, image_size=16)  # 13 batches an epoch
    full, trainer = _fit_recipe(data, tmp_path / "ck", 30, num_workers, save_every=7)
    assert trainer.num_training_batches == 13  # 30 steps run into a third epoch
    for step in (7, 21):  # mid-epoch 0 and mid-epoch 1 (8 batches into it)
        resumed, _ = _fit_recipe(
            data, tmp_path / f"r{step}", 30, num_workers, ckpt=tmp_path / "ck" / f"step={step}.ckpt"
        )
        assert [k for k in full if not torch.equal(full[k], resumed[k])] == []


def test_mid_epoch_resume_without_the_data_order_differs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the control of the test above: with the loader's state not restored, the resumed run is not exact
    data = tmp_path / "data"
    write_synthetic_libero_suite(data, num_tasks=2, num_demos=3, length=10, image_size=16)
    full, _ = _fit_recipe(data, tmp_path / "ck", 12, 0, save_every=7)
    monkeypatch.setattr(ResumableDataLoader, "load_state_dict", lambda self, state: None)
    resumed, _ = _fit_recipe(data, tmp_path / "r", 12, 0, ckpt=tmp_path / "ck" / "step=7.ckpt")
    assert [k for k in full if not torch.equal(full[k], resumed[k])]
