"""Tests of ViewRelianceProbe: hand-computed statistics, protocol hygiene, probe-set selection, precision, cost."""

from __future__ import annotations

import math
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from lightning.pytorch.utilities.exceptions import MisconfigurationException
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).parent))
from _toy import NoProtocolModule, PooledLinearPolicy, PooledViewData, ToyDataset, ToyPolicy  # noqa: E402
from lightning_vrob.callbacks.view_reliance import PROBE_METRICS, ViewRelianceProbe, probe_history  # noqa: E402
from lightning_vrob.metrics import paired_stats  # noqa: E402

EPS = 2 / 255


class LinearLossModule(L.LightningModule):
    """Per-sample loss ``c_t * sum(1 - x_third) + c_w * sum(1 - x_wrist)``: every quantity is known by hand.

    Gradient w.r.t. each pixel: ``-c_v``; black-out of view v adds ``c_v * sum(x_v)``; the one-step attack from
    a uniform start moves each pixel by ``-delta`` with ``delta = max(u - eps, -eps)``, ``u ~ U(-eps, eps)``,
    so the per-pixel loss increase is ``c_v * (eps - max(u, 0))`` in ``[0, c_v * eps]`` with mean ``0.75 c_v eps``.
    """

    def __init__(self, c_third: float = 3.0, c_wrist: float = 1.0, reduction_arg: bool = True) -> None:
        super().__init__()
        self.c = {"third": c_third, "wrist": c_wrist}
        self.scale = nn.Parameter(torch.ones(()))  # a parameter whose .grad must stay None
        self.modes: list[bool] = []
        self.reduction_arg = reduction_arg

    def _per_sample(self, batch: dict[str, Any]) -> Tensor:
        self.modes.append(self.training)
        v = batch["views"]
        return self.scale * sum(self.c[k] * (1 - v[k]).flatten(1).sum(1) for k in ("third", "wrist"))

    def action_loss(self, batch: dict[str, Any], reduction: str = "mean") -> Tensor:
        out = self._per_sample(batch)
        return out if reduction == "none" else out.mean()

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self.log("val/loss", self.action_loss(batch), batch_size=len(batch["instruction"]))


class MeanOnlyLinearLoss(LinearLossModule):
    """The same loss behind the bare protocol ``action_loss(batch) -> scalar`` (no ``reduction`` argument)."""

    def action_loss(self, batch: dict[str, Any]) -> Tensor:  # type: ignore[override]
        return self._per_sample(batch).mean()


def frames(n: int = 8, size: int = 4, value: float | None = 0.5, seed: int = 0) -> list[dict[str, Any]]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        v = {
            k: torch.full((3, size, size), value) if value is not None else torch.rand(3, size, size, generator=g)
            for k in ("third", "wrist")
        }
        out.append({"views": v, "instruction": f"task {i}", "actions": torch.zeros(2, 3)})
    return out


def test_probe_matches_hand_computed_values():
    n_pix = 3 * 4 * 4
    probe = ViewRelianceProbe(frames(8), draws=2, per_draw=8, batch_size=5, eps=EPS)
    probe._build(_FakeTrainer())
    module = LinearLossModule(c_third=3.0, c_wrist=1.0)
    sums = probe.compute_sums(module)
    stats = probe.statistics(sums)
    s = probe.last_samples
    assert s["dloss_third"].shape == (16,)  # 2 draws x 8 frames
    # black-out of view v raises the loss by c_v * sum(x_v) = c_v * 0.5 * n_pix, exactly
    assert torch.allclose(s["blackout_third"], torch.full((16,), 3.0 * 0.5 * n_pix, dtype=torch.float64))
    assert torch.allclose(s["blackout_wrist"], torch.full((16,), 1.0 * 0.5 * n_pix, dtype=torch.float64))
    assert stats["val/probe/blackout_dloss_third"] == pytest.approx(3.0 * 0.5 * n_pix)
    assert stats["val/probe/blackout_dloss_wrist"] == pytest.approx(1.0 * 0.5 * n_pix)
    assert stats["val/probe/blackout_share_third"] == pytest.approx(0.75)
    # input-gradient share: |c_t| / (|c_t| + |c_w|) = 3 / 4, exactly
    assert stats["val/probe/grad_share_third"] == pytest.approx(0.75, rel=1e-6)
    assert stats["val/probe/clean_loss"] == pytest.approx(4.0 * 0.5 * n_pix, rel=1e-6)
    # one-step attack from a random start: per-frame increase in [0, c eps n_pix], mean 0.75 c eps n_pix
    for view, c in (("third", 3.0), ("wrist", 1.0)):
        d = s[f"dloss_{view}"]
        assert bool((d >= -1e-4).all()) and bool((d <= c * EPS * n_pix * (1 + 1e-4)).all())
        assert float(d.mean()) == pytest.approx(0.75 * c * EPS * n_pix, rel=0.08)
    # the logged statistics are the paired statistics of the per-frame values
    ref = paired_stats(s["dloss_third"], s["dloss_wrist"])
    assert stats["val/probe/dloss_third"] == pytest.approx(ref.mean_a)
    assert stats["val/probe/dloss_wrist"] == pytest.approx(ref.mean_b)
    assert stats["val/probe/d_mean"] == pytest.approx(ref.d_mean)
    assert stats["val/probe/t_stat"] == pytest.approx(ref.t_stat)
    assert stats["val/probe/frac_third_gt_wrist"] == 1.0  # 3x the weight on the third view: always larger
    assert ref.t_stat > 10


@pytest.mark.parametrize("model_mode", ["train", "eval"])
@pytest.mark.parametrize("start_training", [True, False])
def test_probe_hygiene_rng_grad_mode_inference(model_mode: str, start_training: bool):
    probe = ViewRelianceProbe(frames(6, value=None), draws=1, per_draw=6, batch_size=4, model_mode=model_mode)
    probe._build(_FakeTrainer())
    module = LinearLossModule().train(start_training)  # Lightning's validation loop puts it in eval mode
    rng = torch.get_rng_state()
    with torch.inference_mode():  # as in Lightning's validation loop
        sums = probe.compute_sums(module)
    assert torch.equal(torch.get_rng_state(), rng)  # the training RNG stream is untouched
    assert module.scale.grad is None
    assert module.modes and all(m == (model_mode == "train") for m in module.modes)  # probed in model_mode
    assert module.training == start_training  # and the module's own mode restored
    again = probe.compute_sums(module)
    assert torch.equal(sums, again)  # a fixed probe: same seeds, same values


class _DropoutPolicy(ToyPolicy):
    """The toy policy with dropout 0.5 in its head and the per-sample loss (training mode draws masks)."""

    def __init__(self) -> None:
        super().__init__(dropout=0.5)

    def action_loss(self, batch: dict[str, Any], reduction: str = "mean") -> Tensor:
        self.training_seen.append(self.training)
        pred = self.head(self.features(batch["views"])).view(-1, self.chunk_len, self.action_dim)
        per = (pred.float() - batch["actions"]).abs().flatten(1).mean(1)
        return per if reduction == "none" else per.mean()


def test_train_mode_compares_frames_under_the_same_dropout_masks():
    """In training mode every loss of a batch re-draws the same masks: a zero perturbation changes nothing."""
    torch.manual_seed(0)
    model = _DropoutPolicy()
    probe = ViewRelianceProbe(ToyDataset(8), draws=1, per_draw=8, batch_size=8, eps=1e-12)
    probe._build(_FakeTrainer())
    probe.compute_sums(model)
    d = probe.last_samples["dloss_third"]
    assert float(d.abs().max()) < 1e-6  # eps ~ 0: same masks, same loss (other masks would differ by ~0.1)
    assert all(model.training_seen)
    evaluated = ViewRelianceProbe(ToyDataset(8), draws=1, per_draw=8, batch_size=8, model_mode="eval")
    evaluated._build(_FakeTrainer())
    model.training_seen.clear()
    evaluated.compute_sums(model)
    assert not any(model.training_seen)
    train_clean = probe.last_samples["clean"]
    assert not torch.allclose(train_clean, evaluated.last_samples["clean"])  # dropout was on in training mode


def test_per_sample_path_equals_loop_path():
    data = frames(6, value=None, seed=3)
    a = ViewRelianceProbe(data, draws=1, per_draw=6, batch_size=3)
    b = ViewRelianceProbe(data, draws=1, per_draw=6, batch_size=3)
    a._build(_FakeTrainer())
    b._build(_FakeTrainer())
    full, loop = LinearLossModule(), MeanOnlyLinearLoss()
    sa, sb = a.compute_sums(full), b.compute_sums(loop)
    assert torch.allclose(sa, sb, rtol=1e-5)
    assert len(loop.modes) > len(full.modes)  # the loop path calls the loss once per frame


class _Indexed(Dataset):
    def __init__(self, n: int = 20) -> None:
        self.items = frames(n, value=None)
        self.calls: list[tuple[Any, ...]] = []

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.items[i]


class _WithProbeIndices(_Indexed):
    def probe_indices(self, n: int, draws: int = 1, seed: int = 0) -> list[list[int]]:
        self.calls.append((n, draws, seed))
        return [[(d + k) % len(self) for k in range(n)] for d in range(draws)]


def test_probe_set_selection_and_sharding():
    ds = _WithProbeIndices()
    probe = ViewRelianceProbe(ds, draws=3, per_draw=4, seed=7)
    probe._build(_FakeTrainer())
    assert ds.calls == [(4, 3, 7)]
    assert probe._items == [(d, (d + k) % 20) for d in range(3) for k in range(4)]
    # without probe_indices: seeded uniform draws without replacement, the same for the same seed
    p1, p2 = (
        ViewRelianceProbe(_Indexed(), draws=2, per_draw=5, seed=1),
        ViewRelianceProbe(_Indexed(), draws=2, per_draw=5, seed=1),
    )
    p1._build(_FakeTrainer())
    p2._build(_FakeTrainer())
    assert p1._items == p2._items and len({i for d, i in p1._items if d == 0}) == 5
    # two ranks split the set without overlap
    r0, r1 = ViewRelianceProbe(ds, draws=3, per_draw=4), ViewRelianceProbe(ds, draws=3, per_draw=4)
    r0._build(_FakeTrainer(world_size=2, global_rank=0))
    r1._build(_FakeTrainer(world_size=2, global_rank=1))
    n0 = sum(len(b["instruction"]) for _, b in r0._batches)
    n1 = sum(len(b["instruction"]) for _, b in r1._batches)
    assert (n0, n1) == (6, 6)
    ids0, ids1 = {i for i, _ in r0._batches}, {i for i, _ in r1._batches}
    assert not ids0 & ids1


def test_probe_accepts_ready_batches_and_compacts_uint8():
    batch = {
        "views": {"third": torch.randint(0, 256, (4, 3, 8, 8)).float() / 255, "wrist": torch.rand(4, 3, 8, 8)},
        "instruction": ["a", "b", "c", "d"],
        "actions": torch.zeros(4, 2, 3),
    }
    probe = ViewRelianceProbe([batch, batch], batch_size=3)
    probe._build(_FakeTrainer())
    sizes = [len(b["instruction"]) for _, b in probe._batches]
    assert sizes == [3, 3, 2]
    cached = probe._batches[0][1]["views"]
    assert cached["third"].dtype == torch.uint8 and cached["wrist"].dtype == torch.float32


def test_probe_validation_errors():
    with pytest.raises(ValueError, match=r"draws: expected an int >= 1, got 0"):
        ViewRelianceProbe(draws=0)
    with pytest.raises(ValueError, match=r"per_draw: expected an int >= 1, got 1.5"):
        ViewRelianceProbe(per_draw=1.5)
    with pytest.raises(ValueError, match=r"eps: expected a finite number > 0 .*got -0.1"):
        ViewRelianceProbe(eps=-0.1)
    with pytest.raises(ValueError, match=r"alpha: expected None or a finite number > 0, got 0"):
        ViewRelianceProbe(alpha=0)
    with pytest.raises(ValueError, match=r"norm: expected one of \['linf', 'l2'\], got 'l1'"):
        ViewRelianceProbe(norm="l1")
    with pytest.raises(ValueError, match=r"model_mode: expected 'train' or 'eval', got 'test'"):
        ViewRelianceProbe(model_mode="test")
    with pytest.raises(ValueError, match=r"float32: expected a bool, got 1"):
        ViewRelianceProbe(float32=1)
    with pytest.raises(ValueError, match=r"at_start: expected a bool, got 'yes'"):
        ViewRelianceProbe(at_start="yes")
    with pytest.raises(ValueError, match=r"progress_bar: expected None or a bool, got 0"):
        ViewRelianceProbe(progress_bar=0)
    with pytest.raises(ValueError, match=r"name: expected None or a non-empty string .*got '/coarse'"):
        ViewRelianceProbe(name="/coarse")
    with pytest.raises(ValueError, match=r"every_n_epochs: expected an int >= 1, got 0"):
        ViewRelianceProbe(every_n_epochs=0)
    with pytest.raises(
        ValueError, match=r"dataset: expected a map-style Dataset or a sequence of batch dicts, got int"
    ):
        ViewRelianceProbe(dataset=3)
    with pytest.raises(ValueError, match=r"per_draw: expected at most len\(dataset\)=20 frames per draw, got 30"):
        ViewRelianceProbe(_Indexed(), per_draw=30)._build(_FakeTrainer())
    with pytest.raises(ValueError, match=r"dataset: ViewRelianceProbe\(dataset=None\) takes the probe frames"):
        ViewRelianceProbe()._build(_FakeTrainer())
    bad = frames(2)
    bad[0]["views"]["third"] = bad[0]["views"]["third"] * 3
    with pytest.raises(
        ValueError, match=r"dataset: probe batch 0 breaks the batch contract: .*expected values in \[0,1\]"
    ):
        ViewRelianceProbe(bad, draws=1, per_draw=2)._build(_FakeTrainer())
    trainer = L.Trainer(
        callbacks=[ViewRelianceProbe(frames(4), draws=1, per_draw=4)],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    with pytest.raises(MisconfigurationException, match=r"has no action_loss\(batch\)"):
        trainer.validate(NoProtocolModule(), DataLoader(frames(2), batch_size=2), verbose=False)


class _FakeTrainer:
    def __init__(self, world_size: int = 1, global_rank: int = 0, datamodule: Any = None) -> None:
        self.world_size, self.global_rank, self.datamodule = world_size, global_rank, datamodule


class _DM(L.LightningDataModule):
    def __init__(self) -> None:
        super().__init__()
        self.train_dataset = _WithProbeIndices(24)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.train_dataset, batch_size=4)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.train_dataset, batch_size=8)


class _Trainable(LinearLossModule):
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        return self.action_loss(batch) * 0.0 + self.scale.sum() * 0.0

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.0)


def test_probe_in_trainer_logs_every_epoch_and_restores(tmp_path):
    probe = ViewRelianceProbe(draws=2, per_draw=6, batch_size=4, every_n_epochs=2)
    dm = _DM()
    trainer = L.Trainer(
        callbacks=[probe],
        max_epochs=4,
        limit_train_batches=2,
        limit_val_batches=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        num_sanity_val_steps=1,
    )
    model = _Trainable()
    trainer.fit(model, datamodule=dm)
    assert dm.train_dataset.calls == [(6, 2, 0)]  # the datamodule's train set picked the frames
    assert [h["epoch"] for h in probe.history] == [1.0, 3.0]  # every 2nd epoch, not during sanity checking
    for name in PROBE_METRICS:
        assert name in trainer.callback_metrics, name
    assert float(trainer.callback_metrics["val/probe/grad_share_third"]) == pytest.approx(0.75, rel=1e-5)
    assert model.scale.grad is None or float(model.scale.grad.abs()) == 0.0
    state = probe.state_dict()
    fresh = ViewRelianceProbe(draws=2, per_draw=6, batch_size=4)
    fresh.load_state_dict(state)
    assert fresh.history == probe.history


def _quiet_trainer(tmp_path: Path, callbacks: list, **kw: Any) -> L.Trainer:
    args: dict[str, Any] = dict(
        callbacks=callbacks,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        num_sanity_val_steps=0,
    )
    args.update(kw)
    return L.Trainer(**args)


def _canonical(entry: dict[str, float]) -> dict[str, float]:
    """A history entry without its timings (which differ from run to run)."""
    return {k: v for k, v in entry.items() if k not in ("val/probe/seconds", "val/probe/cost_fraction")}


def test_at_start_probes_initial_weights_at_step_0(tmp_path):
    from lightning.pytorch.loggers import CSVLogger

    data = PooledViewData()
    probe = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16, at_start=True)
    csv = CSVLogger(tmp_path, name="run", version=0)
    trainer = _quiet_trainer(tmp_path, [probe], max_epochs=1, limit_val_batches=1, logger=csv)
    policy = PooledLinearPolicy(("third", "wrist"), lr=0.5)
    reference = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16)
    reference._build(_FakeTrainer())
    at_init = reference.statistics(reference.compute_sums(PooledLinearPolicy(("third", "wrist"))))
    trainer.fit(policy, DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    assert [h["step"] for h in probe.history] == [0.0, 4.0]  # at start, then the end-of-epoch validation
    start = probe.history[0]
    for k, v in at_init.items():  # the untrained weights' values, not the trained ones'
        assert start[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
    assert probe.history[1]["val/probe/clean_loss"] != pytest.approx(start["val/probe/clean_loss"], rel=1e-3)
    rows = (tmp_path / "run" / "version_0" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    step0 = [r.split(",") for r in rows[1:] if r.split(",")[header.index("step")] == "0"]
    col = header.index("val/probe/d_mean")
    assert [float(r[col]) for r in step0 if r[col]] == [pytest.approx(start["val/probe/d_mean"])]
    # without at_start nothing runs before training; a resumed run (global_step > 0) does not probe at start
    off = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16)
    _quiet_trainer(tmp_path, [off], max_epochs=1, limit_val_batches=1).fit(
        PooledLinearPolicy(), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16)
    )
    assert [h["step"] for h in off.history] == [4.0]
    ckpt = tmp_path / "e1.ckpt"
    trainer.save_checkpoint(ckpt)
    assert probe_history(ckpt) == probe.history  # read back without a trainer (e.g. for the alarm's bands)
    again = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16, at_start=True)
    _quiet_trainer(tmp_path, [again], max_epochs=2, limit_val_batches=1).fit(
        PooledLinearPolicy(), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16), ckpt_path=str(ckpt)
    )
    assert [h["step"] for h in again.history] == [0.0, 4.0, 8.0]  # restored history + one new validation


class _ValidatedToy(ToyPolicy):
    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        pass


@pytest.mark.parametrize("float32", [True, False])
def test_float32_probe_is_unchanged_by_bf16_mixed(tmp_path, float32: bool):
    """Under bf16-mixed the float32 probe gives the fp32 trainer's numbers exactly; the autocast one does not."""
    data = ToyDataset(16)
    runs = {}
    for precision in ("32-true", "bf16-mixed"):
        torch.manual_seed(0)
        model = _ValidatedToy()
        probe = ViewRelianceProbe(data, draws=2, per_draw=8, batch_size=8, float32=float32)
        trainer = _quiet_trainer(tmp_path, [probe], precision=precision)
        trainer.validate(model, DataLoader(data, batch_size=8), verbose=False)
        n_val = 2  # the validation loop's own calls (autocast under bf16-mixed) come first
        runs[precision] = (_canonical(probe.history[-1]), model.autocast_seen[n_val:])
    fp32, bf16 = runs["32-true"], runs["bf16-mixed"]
    assert fp32[1] and not any(fp32[1])
    if float32:
        assert not any(bf16[1])  # autocast disabled inside the probe
        assert bf16[0].keys() == fp32[0].keys()
        for k, v in fp32[0].items():  # bit-identical statistics (nan where a ratio is undefined, in both)
            assert bf16[0][k] == v or (math.isnan(v) and math.isnan(bf16[0][k])), k
    else:
        assert all(bf16[1])  # the trainer's autocast
        assert bf16[0]["val/probe/clean_loss"] != fp32[0]["val/probe/clean_loss"]
        assert bf16[0]["val/probe/d_mean"] != fp32[0]["val/probe/d_mean"]


def test_float32_falls_back_with_half_weights():
    module = LinearLossModule().to(torch.bfloat16)
    probe = ViewRelianceProbe(frames(4), draws=1, per_draw=4)
    probe._build(_FakeTrainer())
    with pytest.warns(UserWarning, match=r"cannot run in float32"):
        probe.compute_sums(module)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        probe.compute_sums(module)  # warned once


@pytest.mark.parametrize(
    ("progress_bar", "trainer_bar", "shown"),
    [(None, False, False), (None, True, True), (False, True, False), (True, False, True)],
)
def test_progress_bar(tmp_path, capsys, progress_bar: bool | None, trainer_bar: bool, shown: bool):
    probe = ViewRelianceProbe(frames(8), draws=1, per_draw=8, batch_size=2, progress_bar=progress_bar)
    trainer = _quiet_trainer(tmp_path, [probe], enable_progress_bar=trainer_bar)
    capsys.readouterr()
    trainer.validate(LinearLossModule(), DataLoader(frames(2), batch_size=2), verbose=False)
    bar = re.search(r"ViewRelianceProbe:\s+\d+%\|", capsys.readouterr().err)  # tqdm's "desc:  25%|##  | 1/4"
    assert (bar is not None) == shown


class _Shifted(_WithProbeIndices):
    """The same frames, but probe_indices picks other ones (e.g. a dataset whose selection rule changed)."""

    def probe_indices(self, n: int, draws: int = 1, seed: int = 0) -> list[list[int]]:
        return [[(i + 5) % len(self) for i in d] for d in super().probe_indices(n, draws=draws, seed=seed)]


def test_resumed_probe_keeps_the_checkpoint_frame_set():
    first = ViewRelianceProbe(_WithProbeIndices(), draws=2, per_draw=4, batch_size=4)
    first._build(_FakeTrainer())
    state = first.state_dict()
    resumed = ViewRelianceProbe(_Shifted(), draws=2, per_draw=4, batch_size=4)
    resumed._build(_FakeTrainer())  # setup runs before the checkpoint is loaded
    assert resumed._items != first._items
    resumed.load_state_dict(state)
    resumed._ensure_built(_FakeTrainer())  # rebuilt before it probes
    assert resumed._items == first._items
    module = LinearLossModule()
    assert torch.equal(resumed.compute_sums(module), first.compute_sums(module))
    with pytest.raises(ValueError, match=r"dataset: the checkpoint's probe set has frame indices \[19\] outside"):
        small = ViewRelianceProbe(_Indexed(19), draws=2, per_draw=4)
        small.load_state_dict({"items": [[0, 19], [0, 1]]})
        small._build(_FakeTrainer())


def test_state_key_and_names():
    a = ViewRelianceProbe(eps=2 / 255)
    assert a.state_key != ViewRelianceProbe(eps=2 / 255, norm="l2").state_key  # linf and l2 probes apart
    assert a.state_key != ViewRelianceProbe(eps=2 / 255, name="b").state_key
    assert a.state_key == ViewRelianceProbe(eps=2 / 255, batch_size=7).state_key  # not what tells them apart
    assert ViewRelianceProbe(name="coarse").metrics_prefix == "val/probe/coarse"


def test_two_named_probes_in_one_trainer(tmp_path):
    data = PooledViewData()
    fine = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16, name="fine")
    coarse = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16, eps=8 / 255, name="coarse")
    trainer = _quiet_trainer(tmp_path, [fine, coarse], max_epochs=1, limit_val_batches=1)
    trainer.fit(PooledLinearPolicy(("wrist",)), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    m = trainer.callback_metrics
    for p, probe in (("fine", fine), ("coarse", coarse)):
        assert float(m[f"val/probe/{p}/dloss_wrist"]) == pytest.approx(probe.history[-1]["val/probe/dloss_wrist"])
    assert float(m["val/probe/coarse/dloss_wrist"]) > 2 * float(m["val/probe/fine/dloss_wrist"])  # 4x the budget
    assert not any(k.startswith("val/probe/d_mean") for k in m)
    with pytest.warns(UserWarning, match=r"2 callbacks log their metrics as 'val/probe/\.\.\.'"):
        twins = [ViewRelianceProbe(data, draws=1, per_draw=8), ViewRelianceProbe(data, draws=1, per_draw=4)]
        _quiet_trainer(tmp_path, twins, max_epochs=1, limit_val_batches=1, limit_train_batches=1).fit(
            PooledLinearPolicy(), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16)
        )


def test_docstring_example_runs():
    import doctest

    import lightning_vrob.callbacks.view_reliance as module

    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.slow
def test_probe_cost_against_validation_epoch():
    """The probe's cost is measured and logged relative to the validation loop (small CNN policy)."""
    from lightning_vrob.module import MultiViewVLAModule

    torch.manual_seed(0)
    data = [
        {
            "views": {"third": torch.rand(3, 32, 32), "wrist": torch.rand(3, 32, 32)},
            "instruction": "pick the bowl",
            "actions": torch.rand(8, 7) * 2 - 1,
            "proprio": torch.zeros(8),
        }
        for _ in range(32)
    ]
    model = MultiViewVLAModule(backbone="cnn", image_size=32, hidden_size=32, head_mlp_dim=64, warmup_steps=0)
    probe = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16)
    trainer = L.Trainer(
        callbacks=[probe],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        enable_checkpointing=False,
    )
    t0 = time.perf_counter()
    trainer.validate(model, DataLoader(data * 10, batch_size=32), verbose=False)  # 320 validation frames
    total = time.perf_counter() - t0
    frac = float(trainer.callback_metrics["val/probe/cost_fraction"])
    secs = float(trainer.callback_metrics["val/probe/seconds"])
    assert 0 < secs < total
    assert math.isfinite(frac) and frac > secs / total  # relative to the loop's batches only, not the whole run
    assert probe.history[-1]["val/probe/seconds"] == pytest.approx(secs)


def test_probe_history_needs_one_probe_in_the_checkpoint(tmp_path):
    data = PooledViewData()
    with pytest.raises(FileNotFoundError, match="checkpoint: .*missing.ckpt' does not exist"):
        probe_history(tmp_path / "missing.ckpt")
    loaders = DataLoader(data, batch_size=8), DataLoader(data, batch_size=16)
    for name, probes in (("none", []), ("two", [ViewRelianceProbe(data, draws=1, per_draw=4, name=n) for n in "ab"])):
        trainer = _quiet_trainer(tmp_path, probes, max_epochs=1, limit_train_batches=1, limit_val_batches=1)
        trainer.fit(PooledLinearPolicy(), *loaders)
        trainer.save_checkpoint(tmp_path / f"{name}.ckpt")
        found = "none" if not probes else "2: "
        with pytest.raises(ValueError, match=f"expected one ViewRelianceProbe state in .*, found {found}"):
            probe_history(tmp_path / f"{name}.ckpt")
