"""Tests of CollapseAlarm: fires on a policy that ignores one view by construction, stays quiet on one using both."""

from __future__ import annotations

import warnings
from types import SimpleNamespace
from typing import Any

import lightning as L
import pytest
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from lightning_vrob.callbacks.fast_at import FastATCallback
from lightning_vrob.callbacks.view_reliance import CollapseAlarm, ViewRelianceProbe, raise_swap_probability
from lightning_vrob.callbacks.view_swap import ViewSwapCallback, at_plus_swap

CHUNK, ADIM = 2, 3


def _true_weight() -> Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.randn(CHUNK * ADIM, 3, generator=g)


class PooledViewData(Dataset):
    """Two cameras seeing the same per-sample state ``s`` (channel brightness) with independent pixel noise.

    Actions are ``a = W s + noise``, so either view alone is informative and a policy may use one or both.
    """

    def __init__(self, n: int = 32, size: int = 8, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        state = torch.rand(n, 3, 1, 1, generator=g) * 0.6 + 0.2
        self.views = {
            v: (state + 0.05 * torch.randn(n, 3, size, size, generator=g)).clamp(0, 1) for v in ("third", "wrist")
        }
        noise = 0.05 * torch.randn(n, CHUNK, ADIM, generator=g)
        self.actions = (state.flatten(1) @ _true_weight().T).view(n, CHUNK, ADIM) + noise

    def __len__(self) -> int:
        return self.actions.shape[0]

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {
            "views": {v: x[i] for v, x in self.views.items()},
            "instruction": "move",
            "actions": self.actions[i],
        }


class PooledLinearPolicy(L.LightningModule):
    """Linear policy on per-view channel means; a view not in ``use_views`` is multiplied by zero (ignored).

    It starts at the data's true weights split over the views it uses (``W / 2`` each with both views, ``W`` on
    the one view otherwise): with both views they carry equal gradient mass; with one view the other gets
    exactly zero gradient and zero black-out effect.
    """

    def __init__(self, use_views: tuple[str, ...] = ("third", "wrist"), lr: float = 0.01) -> None:
        super().__init__()
        w = _true_weight() / len(use_views)
        self.w = nn.ParameterDict({v: nn.Parameter(w.clone()) for v in ("third", "wrist")})
        self.use = {v: float(v in use_views) for v in ("third", "wrist")}
        self.lr = lr

    def _pred(self, views: dict[str, Tensor]) -> Tensor:
        out = sum(self.use[v] * views[v].mean(dim=(2, 3)) @ self.w[v].T for v in ("third", "wrist"))
        return out.view(-1, CHUNK, ADIM)

    def action_loss(self, batch: dict[str, Any], reduction: str = "mean") -> Tensor:
        per = (self._pred(batch["views"]) - batch["actions"]).pow(2).flatten(1).mean(1)
        return per if reduction == "none" else per.mean()

    def predict_action_chunk(self, views: dict[str, Tensor], instruction: list[str], proprio: Tensor | None = None):
        with torch.no_grad():
            return self._pred(views)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        return self.action_loss(batch)

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self.log("val/loss", self.action_loss(batch), batch_size=len(batch["instruction"]))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=self.lr)


def _fit(policy: L.LightningModule, alarm: CollapseAlarm, tmp_path, epochs: int = 4, extra: list | None = None):
    data = PooledViewData()
    probe = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16)
    trainer = L.Trainer(
        callbacks=[probe, alarm, *(extra or [])],
        max_epochs=epochs,
        limit_train_batches=2,
        limit_val_batches=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=tmp_path,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.fit(policy, DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    msgs = [str(w.message) for w in caught if "CollapseAlarm" in str(w.message)]
    return trainer, probe, msgs


@pytest.mark.parametrize(("use_views", "direction"), [(("wrist",), "wrist"), (("third",), "third")])
def test_alarm_fires_on_one_view_policy(tmp_path, use_views, direction):
    alarm = CollapseAlarm(patience=2)
    trainer, probe, msgs = _fit(PooledLinearPolicy(use_views), alarm, tmp_path)
    share = probe.history[-1]["val/probe/grad_share_third"]
    assert share == (0.0 if direction == "wrist" else 1.0)  # the ignored view gets exactly no gradient
    assert [f["direction"] for f in alarm.fired] == [direction, direction]  # fired at validations 2 and 4
    assert [f["step"] for f in alarm.fired] == [4, 8]
    assert any(f"{direction}-dominant view collapse for 2 consecutive validations" in m for m in msgs)
    assert trainer.current_epoch == 4  # action="warn" does not stop


def test_alarm_quiet_on_two_view_policy(tmp_path):
    alarm = CollapseAlarm(patience=2)
    _, probe, msgs = _fit(PooledLinearPolicy(("third", "wrist")), alarm, tmp_path)
    for h in probe.history:
        assert 0.3 < h["val/probe/grad_share_third"] < 0.7
        assert 0.2 < h["val/probe/blackout_share_third"] < 0.8
    assert alarm.fired == [] and not msgs
    assert [h["direction"] for h in alarm.history] == [None] * 4


def test_alarm_stop_action_stops_training(tmp_path):
    alarm = CollapseAlarm(patience=2, action="stop")
    trainer, _, _ = _fit(PooledLinearPolicy(("wrist",)), alarm, tmp_path, epochs=6)
    assert trainer.should_stop and len(alarm.fired) == 1
    assert trainer.current_epoch == 2  # stopped after the 2nd validation instead of running 6 epochs


def test_alarm_swap_action_raises_swap_probability(tmp_path):
    at, swap = at_plus_swap(at_prob=0.75)
    alarm = CollapseAlarm(patience=1, action="swap", swap_increment=0.25, max_swap_prob=0.5)
    _fit(PooledLinearPolicy(("wrist",)), alarm, tmp_path, epochs=2, extra=[at, swap])
    # two firings: 0.25 -> 0.5, then capped at 0.5; AT gives up the steps the swap takes
    assert swap.prob == pytest.approx(0.5) and swap.schedule.offset == pytest.approx(0.5)
    assert at.prob == pytest.approx(0.5) and at.schedule.offset == 0.0
    assert not any(at.is_active(t) and swap.is_active(t) for t in range(2000))
    # resuming re-applies the raised probabilities to fresh callbacks
    at2, swap2 = at_plus_swap(at_prob=0.75)
    alarm2 = CollapseAlarm(patience=1, action="swap")
    alarm2.load_state_dict(alarm.state_dict())
    alarm2.on_train_start(SimpleNamespace(callbacks=[at2, swap2]), None)
    assert (swap2.prob, at2.prob) == (pytest.approx(0.5), pytest.approx(0.5))


def test_raise_swap_probability_grows_upwards_when_it_fits():
    swap = ViewSwapCallback(prob=0.25)  # window [0, 0.25)
    at = FastATCallback(prob=0.5, schedule_offset=0.5)  # window [0.5, 1)
    changes = raise_swap_probability(SimpleNamespace(callbacks=[at, swap]), 0.5)
    assert changes == [(0.25, 0.75)]
    assert (swap.schedule.offset, swap.prob) == (0.0, 0.75)
    assert (at.schedule.offset, at.prob) == (pytest.approx(0.75), pytest.approx(0.25))


def _trainer(**metrics: float) -> SimpleNamespace:
    return SimpleNamespace(
        callback_metrics=dict(metrics),
        sanity_checking=False,
        global_step=0,
        should_stop=False,
        callbacks=[],
        loggers=[],
    )


def test_alarm_streak_logic():
    alarm = CollapseAlarm(monitors=("a", "b"), low=0.2, high=0.8, patience=3)
    seq = [(0.1, 0.5), (0.1, 0.1), (0.5, 0.5), (0.1, 0.5), (0.9, 0.5), (0.9, 0.95), (0.85, 0.5)]
    out = [alarm.update(_trainer(a=a, b=b)) for a, b in seq]
    # a healthy validation resets; a change of direction restarts the count; fires at the 3rd "third" in a row
    assert out == [None, None, None, None, None, None, "third"]
    assert [h["count"] for h in alarm.history] == [1, 2, 0, 1, 1, 2, 3]
    mixed = CollapseAlarm(monitors=("a", "b"), patience=1)
    assert mixed.update(_trainer(a=0.1, b=0.9)) is None  # the shares disagree: no single direction
    strict = CollapseAlarm(monitors=("a", "b"), patience=1, require="all")
    assert strict.update(_trainer(a=0.1, b=0.5)) is None
    assert strict.update(_trainer(a=0.1, b=0.15)) == "wrist"


def test_alarm_skips_missing_metrics_and_restores_state():
    alarm = CollapseAlarm(monitors=("a", "b"), patience=3)
    alarm.update(_trainer(a=0.05, b=0.1))
    with pytest.warns(UserWarning, match=r"CollapseAlarm: metric 'b' is missing or not finite"):
        alarm.update(_trainer(a=0.05, b=float("nan")))  # decided on 'a' alone
    assert alarm.consecutive == 2 and alarm.direction == "wrist"
    assert alarm.update(_trainer()) is None  # nothing to decide on: skipped, neither counted nor reset
    assert alarm.consecutive == 2
    fresh = CollapseAlarm(monitors=("a", "b"), patience=3)
    fresh.load_state_dict(alarm.state_dict())
    assert fresh.update(_trainer(a=0.05, b=0.1)) == "wrist"  # the resumed streak completes
    old = CollapseAlarm(monitors=("a",))
    old.load_state_dict({})  # an old checkpoint without alarm state loads with defaults
    assert old.consecutive == 0 and old.fired == []


def test_alarm_validation_errors():
    with pytest.raises(ValueError, match=r"monitors: expected a non-empty sequence of metric names, got 'x'"):
        CollapseAlarm(monitors="x")
    with pytest.raises(ValueError, match=r"low: expected a number in \[0, 1\], got -0.1"):
        CollapseAlarm(low=-0.1)
    with pytest.raises(ValueError, match=r"low, high: expected low < high, got low=0.6, high=0.4"):
        CollapseAlarm(low=0.6, high=0.4)
    with pytest.raises(ValueError, match=r"patience: expected an int >= 1, got 0"):
        CollapseAlarm(patience=0)
    with pytest.raises(ValueError, match=r"require: expected 'any' or 'all', got 'most'"):
        CollapseAlarm(require="most")
    with pytest.raises(ValueError, match=r"action: expected 'warn', 'stop' or 'swap', got 'panic'"):
        CollapseAlarm(action="panic")
    with pytest.raises(ValueError, match=r"swap_increment: expected > 0 with action='swap', got 0"):
        CollapseAlarm(action="swap", swap_increment=0)
    trainer = L.Trainer(
        callbacks=[CollapseAlarm(action="swap")],
        max_epochs=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    data = PooledViewData(4)
    with pytest.raises(ValueError, match=r"action: CollapseAlarm\(action='swap'\) .* no ViewSwapCallback"):
        trainer.fit(PooledLinearPolicy(), DataLoader(data, batch_size=4))
