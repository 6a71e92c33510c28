"""Tests of ViewRelianceProbe: hand-computed statistics, protocol hygiene, probe-set selection, cost."""

from __future__ import annotations

import math
import time
from typing import Any

import lightning as L
import pytest
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from lightning_vrob.callbacks.view_reliance import PROBE_METRICS, ViewRelianceProbe
from lightning_vrob.metrics import paired_stats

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


def test_probe_hygiene_rng_grad_mode_inference():
    probe = ViewRelianceProbe(frames(6, value=None), draws=1, per_draw=6, batch_size=4)
    probe._build(_FakeTrainer())
    module = LinearLossModule().train()
    rng = torch.get_rng_state()
    with torch.inference_mode():  # as in Lightning's validation loop
        sums = probe.compute_sums(module)
    assert torch.equal(torch.get_rng_state(), rng)  # the training RNG stream is untouched
    assert module.scale.grad is None
    assert module.training and not any(module.modes)  # probed in eval mode, train mode restored
    again = probe.compute_sums(module)
    assert torch.equal(sums, again)  # a fixed probe: same seeds, same values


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
    with pytest.raises(AttributeError, match=r"has no action_loss\(batch\)"):
        trainer.validate(_NoProtocol(), DataLoader(frames(2), batch_size=2), verbose=False)


class _NoProtocol(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.zeros(()))

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        pass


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
