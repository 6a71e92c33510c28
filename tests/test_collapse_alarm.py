"""Tests of CollapseAlarm: fires on a policy that ignores one view by construction, stays quiet on one using both."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
from _toy import PooledLinearPolicy, PooledViewData  # noqa: E402
from lightning_vrob.callbacks.collapse_alarm import CollapseAlarm, raise_swap_probability  # noqa: E402
from lightning_vrob.callbacks.fast_at import FastATCallback  # noqa: E402
from lightning_vrob.callbacks.view_reliance import ViewRelianceProbe  # noqa: E402
from lightning_vrob.callbacks.view_swap import ViewSwapCallback, at_plus_swap  # noqa: E402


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
    # resuming restores the raised probabilities into fresh callbacks: each saves its own window
    at2, swap2 = at_plus_swap(at_prob=0.75)
    assert (at2.state_key, swap2.state_key) == (at.state_key, swap.state_key)  # the key is the constructor's
    at2.load_state_dict(at.state_dict())
    swap2.load_state_dict(swap.state_dict())
    assert (swap2.prob, at2.prob) == (pytest.approx(0.5), pytest.approx(0.5))
    assert (swap2.schedule, at2.schedule) == (swap.schedule, at.schedule)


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


def test_peers_found_by_type_subclasses_included():
    class MySwap(ViewSwapCallback):  # a user's subclass: a class-name match would miss it
        pass

    class MyAT(FastATCallback):
        pass

    swap, at = MySwap(prob=0.25, schedule_offset=0.75), MyAT(prob=0.75)
    assert raise_swap_probability(SimpleNamespace(callbacks=[at, swap]), 0.25) == [(0.25, 0.5)]
    assert (swap.schedule.window, at.schedule.window) == ((0.5, 1.0), (0.0, 0.5))
    other_seed = FastATCallback(prob=0.75, schedule_seed=1)  # independent draws: windows cannot make it exclusive
    raise_swap_probability(SimpleNamespace(callbacks=[other_seed, swap]), 0.25)
    assert other_seed.schedule.window == (0.0, 0.75)


def test_alarm_state_key_and_names(tmp_path):
    a = CollapseAlarm(patience=2)
    assert len({a.state_key, CollapseAlarm(patience=3).state_key, CollapseAlarm(action="stop").state_key}) == 3
    assert CollapseAlarm(name="x").state_key != CollapseAlarm().state_key
    assert CollapseAlarm(name="x").metrics_prefix == "val/alarm/x"
    # two named alarms log their streaks apart
    from lightning.pytorch.loggers import CSVLogger

    quick = CollapseAlarm(monitors=("val/probe/grad_share_third",), patience=1, name="quick")
    patient = CollapseAlarm(monitors=("val/probe/grad_share_third",), patience=3, name="patient")
    data = PooledViewData()
    trainer = L.Trainer(
        callbacks=[ViewRelianceProbe(data, draws=1, per_draw=8, batch_size=8), quick, patient],
        max_epochs=2,
        limit_train_batches=1,
        limit_val_batches=1,
        logger=CSVLogger(tmp_path, name="run", version=0),
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(PooledLinearPolicy(("wrist",)), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    rows = (tmp_path / "run" / "version_0" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    cols = [header.index(f"val/alarm/{n}/consecutive") for n in ("quick", "patient")]
    logged = [[float(r.split(",")[c]) for r in rows[1:] if r.split(",")[c]] for c in cols]
    assert logged == [[1.0, 1.0], [1.0, 2.0]]  # quick fires at 1 (and restarts) each time; patient counts on
    assert len(quick.fired) == 2 and patient.fired == []
