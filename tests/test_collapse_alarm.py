"""Tests of CollapseAlarm: fires on a policy that ignores one view by construction, stays quiet on one using both;
replay_alarm reproduces the callback's decisions from a logged sequence."""

from __future__ import annotations

import csv
import math
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
from _toy import PooledLinearPolicy, PooledViewData  # noqa: E402
from lightning_vrob.callbacks.collapse_alarm import (  # noqa: E402
    CollapseAlarm,
    raise_swap_probability,
    reference_bands,
    replay_alarm,
)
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


def _short_trainer(tmp_path, callbacks: list, epochs: int, logger=False) -> L.Trainer:
    """One training batch and one validation batch per epoch, nothing but the given callbacks and logger."""
    return L.Trainer(
        callbacks=callbacks,
        max_epochs=epochs,
        limit_train_batches=1,
        limit_val_batches=1,
        logger=logger,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=tmp_path,
    )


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
    probe = ViewRelianceProbe(data, draws=1, per_draw=8, batch_size=8)
    trainer = _short_trainer(tmp_path, [probe, quick, patient], 2, CSVLogger(tmp_path, name="run", version=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(PooledLinearPolicy(("wrist",)), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    rows = (tmp_path / "run" / "version_0" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    cols = [header.index(f"val/alarm/{n}/consecutive") for n in ("quick", "patient")]
    logged = [[float(r.split(",")[c]) for r in rows[1:] if r.split(",")[c]] for c in cols]
    assert logged == [[1.0, 1.0], [1.0, 2.0]]  # quick fires at 1 (and restarts) each time; patient counts on
    assert len(quick.fired) == 2 and patient.fired == []


# ------------------------------------------------------------------------------------------------ replay
NAN = float("nan")
# (a, b) per validation: healthy, a wrist streak that a nan keeps (decided on 'a' alone), nothing finite (skipped:
# neither counted nor reset), a mixed validation, a third streak long enough to fire twice at patience 2, a switch
SCRIPT = [
    (0.5, 0.5),
    (0.1, 0.5),
    (0.1, 0.1),
    (0.1, NAN),
    (NAN, NAN),
    (0.15, 0.05),
    (0.9, 0.1),
    (0.9, 0.95),
    (0.9, 0.5),
    (0.85, 0.9),
    (0.95, 0.99),
    (0.1, 0.15),
]
SETTINGS = [
    dict(patience=1, require="any"),
    dict(patience=2, require="any"),
    dict(patience=3, require="any"),
    dict(patience=2, require="all"),
    dict(patience=1, require="all", low=0.12, high=0.92),
]


class _ScriptedShares(PooledLinearPolicy):
    """Logs the shares of :data:`SCRIPT` at each validation, through Lightning's own logging."""

    def validation_step(self, batch, batch_idx):
        a, b = SCRIPT[self.trainer.current_epoch]
        self.log("a", a, batch_size=1)
        self.log("b", b, batch_size=1)


def test_replay_equals_live_callback_on_a_logged_sequence(tmp_path):
    from lightning.pytorch.loggers import CSVLogger

    alarms = [CollapseAlarm(monitors=("a", "b"), name=f"s{i}", **kw) for i, kw in enumerate(SETTINGS)]
    data = PooledViewData()
    trainer = _short_trainer(tmp_path, alarms, len(SCRIPT), CSVLogger(tmp_path, name="run", version=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(_ScriptedShares(), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    # the CSV as the study's records hold it: the shares' rows sit at global_step - 1 (Lightning's logging step)
    with open(tmp_path / "run" / "version_0" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["a"]]
    logged = [{k: float(r[k]) for k in ("a", "b")} for r in rows]
    steps = [int(r["step"]) + 1 for r in rows]
    assert steps == list(range(1, len(SCRIPT) + 1))
    columns = {"a": [a for a, _ in SCRIPT], "b": [b for _, b in SCRIPT]}
    fired_any = []
    for alarm, kw in zip(alarms, SETTINGS, strict=True):
        from_csv = replay_alarm(logged, steps, **kw)
        from_columns = replay_alarm(columns, range(1, len(SCRIPT) + 1), monitors=("a", "b"), **kw)
        for replay in (from_csv, from_columns):
            assert replay.history == alarm.history
            assert [(f["step"], f["direction"]) for f in replay.fired] == [
                (f["step"], f["direction"]) for f in alarm.fired
            ]
            for got, want in zip(replay.fired, alarm.fired, strict=True):
                assert got["values"] == pytest.approx(want["values"])  # float32 in the trainer, float64 here
            assert replay.skipped == [5]  # the all-nan validation
        assert from_csv.counts == {h["step"]: h["count"] for h in alarm.history}
        fired_any.append(from_csv.fired_steps)
    # the script exercises firing, restarting after a firing, and quiet settings
    assert fired_any[0] == [2, 3, 4, 6, 8, 9, 10, 11, 12]
    assert fired_any[1] == [3, 6, 9, 11]  # the nan at 4 counts on 'a' alone, the skipped 5 keeps the streak
    assert fired_any[2] == [4, 10]
    assert fired_any[3] == [4, 11]  # require="all": (0.1, 0.5) and (0.9, 0.5) are healthy
    assert fired_any[4] == [3, 4, 11]


class _DropsThirdView(PooledLinearPolicy):
    """Uses both views for the first two epochs, then ignores the third view (a collapse by construction)."""

    def on_train_epoch_start(self) -> None:
        if self.current_epoch == 2:
            self.use["third"] = 0.0


def test_replay_equals_live_callback_with_the_probe(tmp_path):
    """The probe's own values, healthy then collapsed, replayed under several settings."""
    settings = {
        "default": dict(patience=2),
        "quick": dict(patience=1),
        "all": dict(patience=3, require="all"),
        "narrow": dict(low=0.499, high=0.5, patience=1),
    }
    alarms = [CollapseAlarm(name=n, **kw) for n, kw in settings.items()]
    _, probe, _ = _fit(_DropsThirdView(), alarms[0], tmp_path, epochs=6, extra=alarms[1:])
    steps = [int(h["step"]) for h in probe.history]
    assert steps == [2, 4, 6, 8, 10, 12]
    for alarm, kw in zip(alarms, settings.values(), strict=True):
        replay = replay_alarm(probe.history, steps, monitors=alarm._monitors, **kw)
        assert replay.history == alarm.history
        assert replay.fired_steps == [f["step"] for f in alarm.fired]
    assert [[f["step"] for f in a.fired] for a in alarms] == [[8, 12], [6, 8, 10, 12], [10], [2, 4, 6, 8, 10, 12]]


def test_replay_missing_values_and_forms():
    # None and missing keys are missing; a validation with nothing finite is skipped
    rows = [{"a": 0.1}, {"a": None, "b": 0.1}, {}, {"a": 0.1, "b": math.inf}]
    r = replay_alarm(rows, [1, 2, 3, 4], patience=3)
    assert r.fired_steps == [4] and r.skipped == [3] and r.counts == {1: 1, 2: 2, 4: 3}
    assert r.fired[0]["values"] == {"a": 0.1}
    # only the named monitors decide
    assert replay_alarm(rows, [1, 2, 3, 4], monitors=("b",), patience=1).fired_steps == [2]
    # numpy inputs
    np = pytest.importorskip("numpy")
    assert replay_alarm({"a": np.array([0.1, 0.9])}, np.array([10, 20]), patience=1).fired_steps == [10, 20]


def test_replay_validation_errors():
    ok = {"a": [0.1, 0.2]}
    with pytest.raises(ValueError, match=r"low: expected a number in \[0, 1\], got -0.1"):
        replay_alarm(ok, [1, 2], low=-0.1)
    with pytest.raises(ValueError, match=r"low, high: expected low < high, got low=0.6, high=0.4"):
        replay_alarm(ok, [1, 2], low=0.6, high=0.4)
    with pytest.raises(ValueError, match=r"patience: expected an int >= 1, got 0"):
        replay_alarm(ok, [1, 2], patience=0)
    with pytest.raises(ValueError, match=r"require: expected 'any' or 'all', got 'most'"):
        replay_alarm(ok, [1, 2], require="most")
    with pytest.raises(ValueError, match=r"values: expected sequences of one length, got lengths \{'a': 2, 'b': 1\}"):
        replay_alarm({"a": [0.1, 0.2], "b": [0.1]}, [1, 2])
    with pytest.raises(ValueError, match=r"values: expected a non-empty mapping of metric names to sequences"):
        replay_alarm({"a": 0.1}, [1])
    with pytest.raises(ValueError, match=r"values: expected a mapping .* or a sequence of per-validation mappings"):
        replay_alarm([0.1, 0.2], [1, 2])
    with pytest.raises(ValueError, match=r"steps: expected one step per validation \(2\), got 1 steps"):
        replay_alarm(ok, [1])
    with pytest.raises(ValueError, match=r"steps: expected integers \(the trainer's global_step\), got 1.5"):
        replay_alarm(ok, [1, 1.5])
    with pytest.raises(ValueError, match=r"monitors: expected a non-empty sequence of metric names, got 'a'"):
        replay_alarm(ok, [1, 2], monitors="a")
    with pytest.raises(ValueError, match=r"values: expected numbers or None, got \{'a': 'x'\} at step 2"):
        replay_alarm([{"a": 0.5}, {"a": "x"}], [1, 2])


def test_docstring_examples_run():
    import doctest

    import lightning_vrob.callbacks.collapse_alarm as module

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_a_probe_that_did_not_run_is_not_counted_again(tmp_path):
    """ViewRelianceProbe every second epoch: the alarm counts its measurements, not the stale values between them."""
    data = PooledViewData()
    probe = ViewRelianceProbe(data, draws=1, per_draw=16, batch_size=16, every_n_epochs=2)
    alarm = CollapseAlarm(patience=2)
    trainer = _short_trainer(tmp_path, [probe, alarm], 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(PooledLinearPolicy(("wrist",)), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    probed = [int(h["step"]) for h in probe.history]
    assert probed == [2, 4, 6, 8]  # epochs 2, 4, 6, 8
    assert [h["step"] for h in alarm.history] == probed  # the validations without a probe are skipped
    assert [f["step"] for f in alarm.fired] == [4, 8]  # two real measurements each, never one counted twice


# ------------------------------------------------------------------------------------------------ per-monitor bands
def test_bands_per_monitor_live_and_replayed(tmp_path):
    """Shares of 0.1-0.15 are collapsed under the default band but healthy under a reference band that sits lower;
    the live callback and the replay agree with per-monitor bands, and the banded alarm's state key differs."""
    from lightning.pytorch.loggers import CSVLogger

    bands = {"a": (0.05, 0.9), "b": (0.12, 0.95)}
    banded = CollapseAlarm(monitors=("a", "b"), patience=1, bands=bands, name="banded")
    plain = CollapseAlarm(monitors=("a", "b"), patience=1, name="plain")
    assert banded.bands == bands and plain.bands == {"a": (0.2, 0.8), "b": (0.2, 0.8)}
    assert CollapseAlarm(monitors=("a", "b"), bands={"a": (0.2, 0.8)}).bands["b"] == (0.2, 0.8)
    data = PooledViewData()
    trainer = _short_trainer(tmp_path, [banded, plain], len(SCRIPT), CSVLogger(tmp_path, name="run", version=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(_ScriptedShares(), DataLoader(data, batch_size=8), DataLoader(data, batch_size=16))
    columns = {"a": [a for a, _ in SCRIPT], "b": [b for _, b in SCRIPT]}
    for alarm, kw in ((banded, dict(bands=bands)), (plain, {})):
        replay = replay_alarm(columns, range(1, len(SCRIPT) + 1), monitors=("a", "b"), patience=1, **kw)
        assert replay.history == alarm.history
        assert replay.fired_steps == [f["step"] for f in alarm.fired]
    # (0.1, 0.5) at 2 and (0.1, nan) at 4 are wrist-collapsed under [0.2, 0.8] but healthy in a's (0.05, 0.9);
    # b's 0.1 at 3 and 7 is below its 0.12; (0.9, 0.95) at 8 sits on both high edges (not above): healthy
    assert [f["step"] for f in plain.fired] == [2, 3, 4, 6, 8, 9, 10, 11, 12]
    assert [f["step"] for f in banded.fired] == [3, 6, 7, 11]
    assert banded.state_key != plain.state_key
    # no bands: the state key is the one checkpoints saved before bands existed carry
    assert CollapseAlarm().state_key == (
        "CollapseAlarm{'monitors': ('val/probe/grad_share_third', 'val/probe/blackout_share_third'), 'low': 0.2, "
        "'high': 0.8, 'patience': 3, 'require': 'any', 'action': 'warn'}"
    )


def test_bands_validation_errors():
    with pytest.raises(ValueError, match=r"bands: 'c' is not among the monitors"):
        CollapseAlarm(monitors=("a",), bands={"c": (0.1, 0.9)})
    for bad in ((0.5, 0.4), (0.1,), (-0.1, 0.5), (0.1, 1.5), "ab", (0.1, None)):
        with pytest.raises(ValueError, match=r"bands\['a'\]: expected \(low, high\)"):
            CollapseAlarm(monitors=("a",), bands={"a": bad})
    with pytest.raises(ValueError, match="bands: expected a mapping"):
        replay_alarm({"a": [0.5]}, [1], bands=[(0.1, 0.9)])
    with pytest.raises(ValueError, match=r"bands: 'b' is not among the monitors"):
        replay_alarm({"a": [0.5]}, [1], bands={"b": (0.1, 0.9)})


def test_reference_bands_from_a_logged_run():
    rows = [{"g": 0.28, "b": 0.21}, {"g": 0.24, "b": None}, {"g": 0.21, "b": NAN}, {"g": 0.3, "b": 0.35}]
    bands = reference_bands(rows, monitors=("g", "b"))
    assert bands == {"g": pytest.approx((0.105, 0.65)), "b": pytest.approx((0.105, 0.675))}
    assert reference_bands(rows, monitors=("g",), ratio=0.25) == {"g": pytest.approx((0.0525, 0.825))}
    # the reference itself never falls out of its own bands: a replay on it is quiet by construction
    assert replay_alarm(rows, [1, 2, 3, 4], patience=1, bands=bands).fired == []
    # a collapsed run under the reference's bands: the share falls to a third of the reference's smallest
    assert replay_alarm({"g": [0.25, 0.07]}, [1, 2], patience=1, bands={"g": bands["g"]}).fired_steps == [2]


def test_reference_bands_errors():
    for ratio in (0, 1, 1.5, "half", None):
        with pytest.raises(ValueError, match=r"ratio: expected a number in \(0, 1\)"):
            reference_bands({"g": [0.3]}, ratio=ratio)
    with pytest.raises(ValueError, match="no finite value of 'b'"):
        reference_bands({"g": [0.3, 0.4], "b": [None, NAN]}, monitors=("g", "b"))
    with pytest.raises(ValueError, match="'g' is a share in"):
        reference_bands({"g": [0.3, 1.7]}, monitors=("g",))
    with pytest.raises(ValueError, match="expected numbers or None for 'g'"):
        reference_bands({"g": ["x"]}, monitors=("g",))
    with pytest.raises(ValueError, match="no finite value of 'val/probe/grad_share_third'"):
        reference_bands({"g": [0.3]})  # the default monitors are the alarm's
    with pytest.raises(ValueError, match="values: expected"):
        reference_bands("metrics.csv")
    with pytest.raises(ValueError, match="monitors: expected"):
        reference_bands({"g": [0.3]}, monitors=())


def test_reference_bands_from_a_probe_history_drive_the_live_alarm(tmp_path):
    """Bands read off a two-view run's probe history (at_start left out) are quiet on that run and fire on a
    policy that ignores the third view."""
    _, probe, _ = _fit(PooledLinearPolicy(), CollapseAlarm(), tmp_path / "sft", epochs=3)
    validations = [h for h in probe.history if h["step"] > 0]
    bands = reference_bands(validations)
    assert set(bands) == {"val/probe/grad_share_third", "val/probe/blackout_share_third"}
    assert replay_alarm(validations, [int(h["step"]) for h in validations], patience=1, bands=bands).fired == []
    alarm = CollapseAlarm(bands=bands, patience=1)
    _, _, msgs = _fit(PooledLinearPolicy(("wrist",)), alarm, tmp_path / "collapsed", epochs=2)
    assert [f["direction"] for f in alarm.fired] == ["wrist", "wrist"]
    assert "healthy [" in msgs[0]
