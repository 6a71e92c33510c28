"""Tests of ViewSwapCallback, its composition with FastATCallback (the SFT->AT+Swap recipe), and several instances
of every callback in one Trainer, saved and resumed."""

from __future__ import annotations

import copy
import sys
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities.exceptions import MisconfigurationException
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
from _toy import (  # noqa: E402
    PooledLinearPolicy,
    PooledViewData,
    Recorder,
    ToyDataset,
    ToyPolicy,
    toy_loader,
    trainer_kwargs,
)
from lightning_vrob.callbacks._schedule import StepSchedule  # noqa: E402
from lightning_vrob.callbacks.collapse_alarm import CollapseAlarm  # noqa: E402
from lightning_vrob.callbacks.fast_at import FastATCallback  # noqa: E402
from lightning_vrob.callbacks.view_reliance import ViewRelianceProbe  # noqa: E402
from lightning_vrob.callbacks.view_swap import ViewSwapCallback, at_plus_swap  # noqa: E402

EPS = 8 / 255


pytestmark = pytest.mark.usefixtures("quiet_lightning")


def fit(callbacks: list, *, n: int = 16, batch_size: int = 4, **kw: Any) -> L.Trainer:
    L.seed_everything(0, verbose=False)
    kw.setdefault("max_steps", 2)
    trainer = L.Trainer(callbacks=callbacks, **trainer_kwargs(**kw))
    trainer.fit(ToyPolicy(), toy_loader(n=n, batch_size=batch_size))
    return trainer


def batches(n: int = 16, batch_size: int = 4) -> list[dict[str, Any]]:
    ds = ToyDataset(n)
    return [
        {
            "third": ds.third[i : i + batch_size],
            "wrist": ds.wrist[i : i + batch_size],
            "actions": ds.actions[i : i + batch_size],
            "proprio": ds.proprio[i : i + batch_size],
            "instruction": ds.instruction[i : i + batch_size],
        }
        for i in range(0, n, batch_size)
    ]


def classify(seen: dict[str, torch.Tensor], clean: dict[str, Any]) -> list[str]:
    """Per sample: 'clean', 'swap_third', 'swap_wrist', 'drop_third', 'drop_wrist', 'perturbed' or 'other'."""
    out = []
    for i in range(seen["third"].shape[0]):
        same = {v: torch.equal(seen[v][i], clean[v][i]) for v in ("third", "wrist")}
        if all(same.values()):
            out.append("clean")
            continue
        changed = [v for v in same if not same[v]]
        if len(changed) == 1:
            v = changed[0]
            if float(seen[v][i].abs().max()) == 0.0:
                out.append(f"drop_{v}")
                continue
            donors = [j for j in range(clean[v].shape[0]) if j != i and torch.equal(seen[v][i], clean[v][j])]
            if donors:
                out.append(f"swap_{v}")
                continue
        d = max(float((seen[v][i] - clean[v][i]).abs().max()) for v in ("third", "wrist"))
        out.append("perturbed" if d <= EPS + 1e-6 else "other")
    return out


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"prob": -0.1}, r"prob: expected a number in \[0, 1\], got -0.1"),
        ({"mode": "shuffle"}, r"mode: expected one of \['swap', 'dropout', 'noise'\], got 'shuffle'"),
        ({"views": "side"}, r"views: expected one of \['both', 'third', 'wrist'\], got 'side'"),
        ({"sample_prob": 2}, r"sample_prob: expected a number in \[0, 1\], got 2"),
        ({"seed": "x"}, "seed: expected an int, got 'x'"),
        ({"prob": 0.5, "schedule_offset": 0.6}, "schedule_offset: the window"),
        ({"schedule_seed": None}, "schedule_seed: expected an int, got None"),
    ],
)
def test_constructor_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ViewSwapCallback(**kwargs)


def test_swap_semantics_in_training() -> None:
    rec = Recorder()
    cb = ViewSwapCallback(prob=1.0)
    fit([cb, rec], max_steps=4)
    n_third = 0
    for seen, keys, clean in zip(rec.views, rec.batch_keys, batches(), strict=True):
        kinds = classify(seen, clean)
        assert all(k in ("swap_third", "swap_wrist") for k in kinds), kinds  # every sample, exactly one view
        n_third += kinds.count("swap_third")
        assert keys["instruction"] == clean["instruction"]
        assert torch.equal(keys["actions"], clean["actions"]) and torch.equal(keys["proprio"], clean["proprio"])
    assert 0 < n_third < 16


@pytest.mark.parametrize("views", ["third", "both"])
def test_sample_fraction_and_frac_logging(views: str) -> None:
    rec = Recorder()
    trainer = fit(
        [ViewSwapCallback(prob=1.0, views=views, sample_prob=0.5, seed=3), rec],
        max_steps=8,
        n=64,
        batch_size=8,
        log_every_n_steps=1,
    )
    per_batch = [classify(seen, clean) for seen, clean in zip(rec.views, batches(64, 8), strict=True)]
    kinds = [k for b in per_batch for k in b]
    assert set(kinds) <= ({"swap_third", "clean"} if views == "third" else {"swap_third", "swap_wrist", "clean"})
    assert 0.3 < sum(k != "clean" for k in kinds) / len(kinds) < 0.7
    # the logged fractions are those of the last step's batch, counted from the views that reached training_step
    last = per_batch[-1]
    m = trainer.callback_metrics
    assert float(m["train/swap/active"]) == 1.0
    assert float(m["train/swap/frac_third"]) == last.count("swap_third") / 8
    assert float(m["train/swap/frac_samples"]) == sum(k != "clean" for k in last) / 8
    if views == "both":  # both views chosen over the run, so frac_third does not simply equal frac_samples
        assert 0 < kinds.count("swap_third") < sum(k != "clean" for k in kinds)


@pytest.mark.parametrize("mode", ["dropout", "noise"])
def test_dropout_and_noise_modes(mode: str) -> None:
    rec = Recorder()
    fit([ViewSwapCallback(prob=1.0, mode=mode), rec], max_steps=2)
    for seen, clean in zip(rec.views, batches(), strict=False):
        kinds = classify(seen, clean)
        if mode == "dropout":
            assert all(k in ("drop_third", "drop_wrist") for k in kinds), kinds
        else:
            assert all(k == "other" for k in kinds), kinds
            assert 0.0 <= float(seen["third"].min()) and float(seen["wrist"].max()) <= 1.0
            for i in range(seen["third"].shape[0]):  # exactly one view of each sample untouched
                same = [torch.equal(seen[v][i], clean[v][i]) for v in ("third", "wrist")]
                assert sum(same) == 1


def test_batch_of_one_warns_once_and_skips() -> None:
    rec = Recorder()
    with pytest.warns(UserWarning, match="a batch of size 1 cannot be swapped") as record:
        trainer = fit([ViewSwapCallback(prob=1.0), rec], max_steps=3, n=3, batch_size=1, log_every_n_steps=1)
    assert sum("cannot be swapped" in str(w.message) for w in record) == 1
    ds = ToyDataset(3)
    for i, seen in enumerate(rec.views):
        assert torch.equal(seen["third"][0], ds.third[i]) and torch.equal(seen["wrist"][0], ds.wrist[i])
    assert float(trainer.callback_metrics["train/swap/active"]) == 0.0


def test_rejects_non_contract_batch() -> None:
    cb = ViewSwapCallback(prob=1.0)
    with pytest.raises(MisconfigurationException, match=r"batch\['views'\] has no view\(s\) \['wrist'\]"):
        cb.on_train_batch_start(
            type("T", (), {"global_step": 0, "global_rank": 0})(), ToyPolicy(), {"views": {"third": 1}}, 0
        )


def test_at_plus_swap_split_over_1000_steps() -> None:
    at, swap = at_plus_swap(0.75)
    assert isinstance(at, FastATCallback) and isinstance(swap, ViewSwapCallback)
    at_steps = [at.is_active(t) for t in range(1000)]
    swap_steps = [swap.is_active(t) for t in range(1000)]
    assert not any(a and s for a, s in zip(at_steps, swap_steps, strict=True))  # mutually exclusive
    assert abs(sum(at_steps) / 1000 - 0.75) <= 0.03
    assert abs(sum(swap_steps) / 1000 - 0.25) <= 0.03
    assert all(a or s for a, s in zip(at_steps, swap_steps, strict=True))
    # the same split via explicit constructor arguments, for a different schedule seed
    at2, swap2 = (
        FastATCallback(prob=0.75, schedule_seed=9),
        ViewSwapCallback(prob=0.25, schedule_seed=9, schedule_offset=0.75),
    )
    a2 = sum(at2.is_active(t) for t in range(1000))
    assert abs(a2 / 1000 - 0.75) <= 0.03
    assert not any(at2.is_active(t) and swap2.is_active(t) for t in range(1000))
    # a window inside AT's [0, 0.75) with the same seed: a quarter of the steps, each of them an AT step
    inner = [t for t in range(1000) if StepSchedule(0.25, 0.0, 9).active(t)]
    assert abs(len(inner) / 1000 - 0.25) <= 0.05 and all(at2.is_active(t) for t in inner)  # binomial sd 0.014
    assert not at2.schedule.overlaps(swap2.schedule) and at2.schedule.overlaps(StepSchedule(0.25, 0.0, 9))
    with pytest.raises(ValueError, match="swap_prob: at_prob \\+ swap_prob must be <= 1"):
        at_plus_swap(0.8, 0.3)
    # not exclusive: both windows start at 0 (the swap's steps are a subset of AT's), the sum may exceed 1
    at3, swap3 = at_plus_swap(0.8, 0.3, exclusive=False, swap_views="wrist", sample_prob=0.5, eps=EPS)
    assert (at3.schedule.window, swap3.schedule.window) == ((0.0, 0.8), (0.0, 0.3))
    assert (swap3.views, swap3.sample_prob, at3.eps_at(10**6)["third"]) == ("wrist", 0.5, EPS)
    shared = [t for t in range(1000) if swap3.is_active(t)]
    assert shared and all(at3.is_active(t) for t in shared)
    with pytest.raises(ValueError, match="exclusive: expected a bool, got 'yes'"):
        at_plus_swap(exclusive="yes")  # type: ignore[arg-type]


def test_at_plus_swap_takes_view_swap_arguments_by_their_own_names() -> None:
    # swap_kwargs is the counterpart of **fast_at_kwargs: ViewSwapCallback's own names, which win over swap_views/...
    at, swap = at_plus_swap(0.6, swap_views="third", swap_kwargs={"views": "wrist", "seed": 3, "name": "w"}, eps=EPS)
    assert (swap.views, swap.seed, swap.metrics_prefix, swap.mode, swap.schedule.window) == (
        "wrist",
        3,
        "train/swap/w",
        "swap",
        (0.6, 1.0),
    )
    assert at.schedule.window == (0.0, 0.6) and at.schedule.seed == swap.schedule.seed == 0
    with pytest.raises(ValueError, match=r"swap_kwargs: \['prob', 'schedule_offset'\] set the schedule"):
        at_plus_swap(swap_kwargs={"prob": 0.5, "schedule_offset": 0.1})


def test_at_plus_swap_in_training() -> None:
    """Each optimiser step is either adversarial or swapped, as the schedule says (accumulation 2)."""
    rec = Recorder()
    at, swap = at_plus_swap(0.5, eps=EPS, ramp_steps=0)
    steps = 8
    fit([at, swap, rec], max_steps=steps, accumulate_grad_batches=2, n=64, batch_size=4)
    cleans = batches(64, 4)
    for k, seen in enumerate(rec.views):
        step = k // 2
        kinds = set(classify(seen, cleans[k]))
        if at.is_active(step):
            assert kinds == {"perturbed"}, (step, kinds)
        else:
            assert swap.is_active(step) and kinds <= {"swap_third", "swap_wrist"}, (step, kinds)
    assert len({at.is_active(t) for t in range(steps)}) == 2  # both kinds occurred


class NoRestore(ViewSwapCallback):
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass


@pytest.mark.parametrize("cls", [ViewSwapCallback, NoRestore])
def test_resume_reproduces_swaps(tmp_path: Path, cls: type) -> None:
    full = Recorder()
    fit([ViewSwapCallback(prob=1.0, seed=4), full], max_epochs=2, max_steps=-1, n=32, batch_size=8)
    first = Recorder()
    trainer = fit([cls(prob=1.0, seed=4), first], max_epochs=1, max_steps=-1, n=32, batch_size=8)
    ckpt = tmp_path / "e1.ckpt"
    trainer.save_checkpoint(ckpt)
    second = Recorder()
    trainer = L.Trainer(callbacks=[cls(prob=1.0, seed=4), second], **trainer_kwargs(max_epochs=2))
    trainer.fit(ToyPolicy(), toy_loader(n=32, batch_size=8), ckpt_path=str(ckpt))
    resumed = first.views + second.views
    same = all(torch.equal(a[v], b[v]) for a, b in zip(full.views, resumed, strict=True) for v in a)
    assert same == (cls is ViewSwapCallback)
    cb = ViewSwapCallback()
    cb.load_state_dict({})
    assert cb.state_dict() == {"version": 1, "batches_seen": 0, "seed": 0, "warned": False, "schedule": [0.25, 0.0]}
    cb.load_state_dict({"schedule": [0.5, 0.5]})  # raised by CollapseAlarm(action="swap") during the run
    assert cb.schedule == StepSchedule(0.5, 0.5)


@pytest.mark.parametrize(
    "module",
    [
        "lightning_vrob.callbacks.fast_at",
        "lightning_vrob.callbacks.view_swap",
        "lightning_vrob.callbacks.collapse_alarm",
        "lightning_vrob.callbacks._common",
    ],
)
def test_docstring_examples_run(module: str) -> None:
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


# ------------------------------------------------------------------------------------- several instances


def _two_of_each(data: PooledViewData) -> list:
    """Two instances of every stateful callback, told apart by their arguments (and names, for their metrics).

    The four batch-editing callbacks have disjoint windows of one schedule, so no step has two of them and their
    order in the list does not matter: the resumed Trainer gets them in reverse order, so only the state keys can
    route each instance's state back to it.
    """
    return [
        ViewSwapCallback(prob=0.25, schedule_offset=0.75, seed=1, name="swap"),
        ViewSwapCallback(prob=0.25, mode="dropout", views="wrist", schedule_offset=0.5, seed=2, name="drop"),
        FastATCallback(eps=4 / 255, alpha=2 / 255, views="third", prob=0.25, ramp_steps=3, seed=3, name="third"),
        FastATCallback(
            eps=2 / 255,
            alpha=1 / 255,
            views="wrist",
            prob=0.25,
            schedule_offset=0.25,
            ramp_steps=3,
            seed=4,
            name="wrist",
        ),
        ViewRelianceProbe(data, draws=1, per_draw=8, batch_size=8, at_start=True, name="fine"),
        ViewRelianceProbe(data, draws=2, per_draw=4, batch_size=8, eps=8 / 255, seed=1, name="coarse"),
        CollapseAlarm(monitors=("val/probe/fine/grad_share_third",), patience=1, name="fast"),
        CollapseAlarm(monitors=("val/probe/coarse/grad_share_third",), patience=2, name="slow"),
    ]


class _Snapshot(Callback):
    """The states of the other callbacks at train start (after a checkpoint was restored), by state key."""

    def __init__(self) -> None:
        self.states: dict[str, Any] = {}

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.states = {cb.state_key: copy.deepcopy(cb.state_dict()) for cb in trainer.callbacks[1:] if cb.state_dict()}


def _comparable(state: dict[str, Any]) -> dict[str, Any]:
    """A callback state without the probe's timings, which differ from run to run."""
    out = dict(state)
    if "history" in out:
        out["history"] = [
            {k: v for k, v in h.items() if not k.endswith(("/seconds", "/cost_fraction"))} for h in out["history"]
        ]
    return out


def test_two_of_each_callback_train_save_and_resume(tmp_path: Path) -> None:
    data = PooledViewData()
    kw = dict(
        limit_val_batches=1, num_sanity_val_steps=0, log_every_n_steps=1, enable_checkpointing=False, logger=False
    )

    def run(callbacks: list, epochs: int, ckpt: Path | None = None) -> tuple[L.Trainer, Recorder, _Snapshot]:
        L.seed_everything(0, verbose=False)
        rec, snap = Recorder(), _Snapshot()
        trainer = L.Trainer(callbacks=[snap, *callbacks, rec], **trainer_kwargs(tmp_path, max_epochs=epochs, **kw))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", ".*CollapseAlarm.*")
            trainer.fit(
                PooledLinearPolicy(("wrist",)),
                DataLoader(data, batch_size=8),
                DataLoader(data, batch_size=16),
                ckpt_path=None if ckpt is None else str(ckpt),
            )
        return trainer, rec, snap

    full_cbs = _two_of_each(data)
    _, full, _ = run(full_cbs, 3)
    assert len({cb.state_key for cb in full_cbs}) == 8
    cleans = [{v: data.views[v][i : i + 8] for v in ("third", "wrist")} for i in range(0, 32, 8)] * 3
    kinds = [set(classify(seen, clean)) for seen, clean in zip(full.views, cleans, strict=True)]
    assert {"swap_third", "swap_wrist"} & set().union(*kinds) and {"drop_wrist"} <= set().union(*kinds)
    assert {"perturbed"} in kinds  # both kinds of step occurred
    for alarm in full_cbs[6:]:
        assert alarm.fired  # the wrist-only policy makes both alarms fire, at their own patience
    assert len(full_cbs[6].fired) == 3 and len(full_cbs[7].fired) == 1

    first_cbs = _two_of_each(data)
    trainer, first, _ = run(first_cbs, 2)
    ckpt = tmp_path / "epoch2.ckpt"
    trainer.save_checkpoint(ckpt)
    saved = torch.load(ckpt, weights_only=True)["callbacks"]
    resumed_cbs = _two_of_each(data)[::-1]
    _, second, snap = run(resumed_cbs, 3, ckpt)
    # every instance got its own state back (by key, although the list order was reversed)
    assert snap.states.keys() == {cb.state_key for cb in resumed_cbs}
    for key, state in snap.states.items():
        assert _comparable(state) == _comparable(saved[key]), key
    # ... and the resumed run continues as the uninterrupted one: same AT perturbations and swap decisions
    resumed = first.views + second.views
    assert len(resumed) == len(full.views) == 12
    for k, (a, b) in enumerate(zip(full.views, resumed, strict=True)):
        assert all(torch.equal(a[v], b[v]) for v in a), k
    # the same final states: counters, probe frame sets and histories, alarm streaks and firings
    by_key = {cb.state_key: cb for cb in resumed_cbs}
    for cb in full_cbs:
        assert _comparable(by_key[cb.state_key].state_dict()) == _comparable(cb.state_dict()), cb.state_key
