"""Tests of FastATCallback under a real Trainer on the toy policy (CPU, float32 unless stated)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities.exceptions import MisconfigurationException

sys.path.insert(0, str(Path(__file__).parent))
from _toy import (  # noqa: E402
    NoProtocolModule,
    Recorder,
    Replay,
    ToyDataset,
    ToyPolicy,
    ignore_lightning_noise,
    max_grad_diff,
    toy_loader,
    trainer_kwargs,
)
from lightning_vrob.attacks import get_attack, pgd, register_attack, registered_attacks  # noqa: E402
from lightning_vrob.batch import replace_views  # noqa: E402
from lightning_vrob.callbacks._schedule import StepSchedule  # noqa: E402
from lightning_vrob.callbacks.fast_at import FastATCallback  # noqa: E402

EPS = 8 / 255
N = 16  # dataset size; batch size 4 -> 4 micro-batches per epoch


pytestmark = pytest.mark.usefixtures("quiet_lightning")


def fit(
    callbacks: list[Callback], *, model_kw: dict | None = None, n: int = N, batch_size: int = 4, **kw: Any
) -> tuple[ToyPolicy, L.Trainer]:
    L.seed_everything(0, verbose=False)
    model = ToyPolicy(**(model_kw or {}))
    kw.setdefault("max_steps", 2)
    trainer = L.Trainer(callbacks=callbacks, **trainer_kwargs(**kw))
    trainer.fit(model, toy_loader(n=n, batch_size=batch_size))
    return model, trainer


def clean_views(n: int = N, batch_size: int = 4) -> list[dict[str, torch.Tensor]]:
    ds = ToyDataset(n)
    return [
        {"third": ds.third[i : i + batch_size], "wrist": ds.wrist[i : i + batch_size]} for i in range(0, n, batch_size)
    ]


class LeakyAttack(Callback):
    """A deliberately wrong attack: ``loss.backward()`` instead of ``autograd.grad`` (negative control)."""

    @torch.enable_grad()
    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):  # type: ignore[override]
        views = {k: v.clone().requires_grad_(True) for k, v in batch["views"].items()}
        pl_module.action_loss(replace_views(batch, views)).backward()
        batch["views"] = {k: (v + EPS * v.grad.sign()).clamp(0, 1).detach() for k, v in views.items()}


# ---------------------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"eps": -1.0}, "eps: expected a finite number >= 0 for view 'third', got -1.0"),
        ({"eps": 2.0}, r"eps: expected a budget in \[0, 1\] pixel units .*for norm='linf', got 2.0"),
        ({"eps": float("inf"), "norm": "l2"}, "eps: expected a finite number >= 0 for view 'third', got inf"),
        ({"eps": -0.5, "norm": "l2"}, "eps: expected a finite number >= 0 for view 'third', got -0.5"),
        ({"eps": {"third": 0.1, "side": 0.1}}, r"eps: unknown view\(s\) \['side'\]"),
        ({"eps": {"third": 0.1}}, r"eps: no budget for target view\(s\) \['wrist'\]"),
        ({"alpha": 0.0}, "alpha: expected a step size > 0, got 0.0"),
        ({"alpha": -1.0}, "alpha: expected a finite number >= 0"),
        ({"steps": 0}, "steps: expected an int >= 1, got 0"),
        ({"norm": "l1"}, r"norm: expected one of \['linf', 'l2'\], got 'l1'"),
        ({"views": "left"}, r"views: expected one of \['both', 'third', 'wrist'\], got 'left'"),
        ({"prob": 1.5}, r"prob: expected a number in \[0, 1\], got 1.5"),
        ({"prob": 0.5, "schedule_offset": 0.75}, "schedule_offset: the window"),
        ({"ramp_steps": -1}, "ramp_steps: expected an int >= 0, got -1"),
        ({"seed": 1.5}, "seed: expected an int, got 1.5"),
        ({"model_mode": "test"}, "model_mode: expected 'train' or 'eval', got 'test'"),
        ({"log_clean_loss": "yes"}, "log_clean_loss: expected a bool, got 'yes'"),
        ({"guard_every_n_steps": 0}, "guard_every_n_steps: expected an int >= 1, got 0"),
        ({"guard_steps": 0}, "guard_steps: expected an int >= 1, got 0"),
        ({"guard_ratio": 2}, r"guard_ratio: expected a number in \[0, 1\], got 2"),
        ({"name": ""}, "name: expected None or a non-empty string without leading/trailing '/', got ''"),
    ],
)
def test_constructor_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FastATCallback(**kwargs)


def test_requires_action_loss() -> None:
    trainer = L.Trainer(callbacks=[FastATCallback()], **trainer_kwargs(max_steps=1))
    with pytest.raises(MisconfigurationException, match="needs the LightningModule to implement `action_loss"):
        trainer.fit(NoProtocolModule(), toy_loader())


def test_rejects_non_contract_batch() -> None:
    class TupleBatches(ToyPolicy):
        def train_dataloader(self):
            ds = ToyDataset(8)
            return torch.utils.data.DataLoader(list(zip(ds.third, ds.actions, strict=True)), batch_size=4)

    trainer = L.Trainer(callbacks=[FastATCallback()], **trainer_kwargs(max_steps=1))
    with pytest.raises(MisconfigurationException, match=r"expects dict batches with batch\['views'\]"):
        trainer.fit(TupleBatches())


# ---------------------------------------------------------------------------------------- gradient hygiene


@pytest.mark.parametrize(
    ("accumulate", "precision", "model_kw"),
    [
        (1, "32-true", {}),
        (2, "32-true", {}),
        (2, "32-true", {"dropout": 0.3}),  # the attack must not shift the dropout RNG stream
        (2, "32-true", {"batchnorm": True}),  # nor the BatchNorm running statistics
        (2, "bf16-mixed", {}),
    ],
)
def test_grads_equal_clean_run_on_perturbed_input(accumulate: int, precision: str, model_kw: dict) -> None:
    kw = dict(max_steps=3, accumulate_grad_batches=accumulate, precision=precision, model_kw=model_kw, n=24)
    rec = Recorder()
    model, _ = fit([FastATCallback(eps=EPS, alpha=EPS / 2, ramp_steps=0), rec], **kw)
    assert len(rec.grads) == 3 and len(rec.views) == 3 * accumulate
    assert model.loss_calls == 2 * len(rec.views)  # one attack forward per micro-batch + the training step
    replay = Recorder()
    clean_model, _ = fit([Replay(rec.views), replay], **kw)
    assert max_grad_diff(rec.grads, replay.grads) == 0.0
    for (n, a), (_, b) in zip(model.state_dict().items(), clean_model.state_dict().items(), strict=True):
        assert torch.equal(a, b), n  # parameters and buffers (BN running stats) after training
    if precision == "bf16-mixed":
        assert all(model.autocast_seen) and len(model.autocast_seen) == 2 * len(rec.views)
    else:
        assert not any(model.autocast_seen)


def test_leaky_attack_is_detected() -> None:
    """Negative control: the comparison above catches an attack that calls ``loss.backward()``."""
    kw = dict(max_steps=2, accumulate_grad_batches=2)
    rec = Recorder()
    fit([LeakyAttack(), rec], **kw)
    replay = Recorder()
    fit([Replay(rec.views), replay], **kw)
    assert max_grad_diff(rec.grads, replay.grads) > 1e-4


@pytest.mark.parametrize("model_mode", ["train", "eval"])
def test_mode_restored(model_mode: str) -> None:
    rec = Recorder()

    class PartlyFrozen(ToyPolicy):
        def on_train_batch_start(self, batch, batch_idx):  # a submodule deliberately kept in eval
            self.encoders["wrist"].eval()

    L.seed_everything(0, verbose=False)
    model = PartlyFrozen(dropout=0.2)
    trainer = L.Trainer(
        callbacks=[FastATCallback(eps=EPS, ramp_steps=0, model_mode=model_mode), rec], **trainer_kwargs(max_steps=2)
    )
    trainer.fit(model, toy_loader())
    # attack call then training-step call, per micro-batch
    assert model.training_seen == [model_mode == "train", True] * 2
    assert model.training and not model.encoders["wrist"].training and model.head.training


# ------------------------------------------------------------------------------------------- semantics


@pytest.mark.parametrize(("target", "other"), [("third", "wrist"), ("wrist", "third")])
@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_single_view_perturbation(target: str, other: str, norm: str) -> None:
    eps = EPS if norm == "linf" else 0.5
    rec = Recorder()
    fit([FastATCallback(eps=eps, views=target, norm=norm, ramp_steps=0), rec], max_steps=3)
    for seen, clean in zip(rec.views, clean_views(), strict=False):
        assert torch.equal(seen[other], clean[other])
        d = seen[target] - clean[target]
        assert 0.0 <= float(seen[target].min()) and float(seen[target].max()) <= 1.0
        if norm == "linf":
            assert EPS / 2 < float(d.abs().max()) <= EPS + 1e-6
        else:
            assert float(d.flatten(1).norm(dim=1).max()) <= eps * (1 + 1e-5)
            assert float(d.flatten(1).norm(dim=1).max()) > eps / 2


def test_l2_budget_above_one_trains_and_is_bounded_by_the_image_cube() -> None:
    """The paper's l2 ablation (eps = 2, larger than any l_inf budget) trains; a budget no image allows fails."""
    cb = FastATCallback(eps=2.0, norm="l2", ramp_steps=0, alpha=4.0)
    rec = Recorder()
    fit([cb, rec], max_steps=2)
    norms = [
        float((s[v] - c[v]).flatten(1).norm(dim=1).max())
        for s, c in zip(rec.views, clean_views(), strict=False)
        for v in ("third", "wrist")
    ]
    assert max(norms) <= 2.0 * (1 + 1e-5) and min(norms) > 1.0  # the whole-view l2 ball of radius 2
    diameter = (3 * 16 * 16) ** 0.5  # 27.7 for the toy's 3 x 16 x 16 views
    ok = FastATCallback(eps=diameter, norm="l2", ramp_steps=0)
    fit([ok], max_steps=1)
    too_far = FastATCallback(eps={"third": 1.0, "wrist": 30.0}, norm="l2")
    with pytest.raises(
        ValueError,
        match=r"eps: the l2 budget 30.0 of view 'wrist' exceeds the l2 diameter .* 27.71 of its \(3, 16, 16\) images",
    ):
        fit([too_far], max_steps=1)


def test_linf_large_step_is_eps_sign_grad_in_training() -> None:
    """With alpha >= 2 eps the applied perturbation is eps * sign(grad of the loss at the random start)."""
    rec = Recorder()
    model, _ = fit([FastATCallback(eps=EPS, alpha=2 * EPS, ramp_steps=0), rec], max_steps=1)
    L.seed_everything(0, verbose=False)
    fresh = ToyPolicy()  # the weights the attack saw
    clean = clean_views()[0]
    d = rec.views[0]["third"] - clean["third"]
    inner = ((clean["third"] > EPS) & (clean["third"] < 1 - EPS)).float()
    assert torch.allclose(d.abs() * inner, EPS * inner, atol=1e-6)
    # the sign agrees with the gradient at the clean input on almost every pixel (the model is smooth)
    v = {k: t.clone().requires_grad_(True) for k, t in clean.items()}
    batch = next(iter(toy_loader(batch_size=4)))
    g = torch.autograd.grad(fresh.action_loss(replace_views(batch, v)), v["third"])[0]
    agree = float(((d.sign() == g.sign()).float() * inner).sum() / inner.sum())
    assert agree > 0.95


def _zero_start_pgd(loss_fn: Any, views: Any, eps: Any, steps: int, **kwargs: Any) -> dict[str, torch.Tensor]:
    """An attack registered by a test: PGD from ``delta = 0`` instead of a random start (counts its calls)."""
    _zero_start_pgd.calls += 1  # type: ignore[attr-defined]
    return pgd(loss_fn, views, eps, steps, random_init=False, **kwargs)


_zero_start_pgd.calls = 0  # type: ignore[attr-defined]


def test_attack_is_chosen_by_its_registered_name() -> None:
    """A new attack is one function plus one ``register_attack`` line; the callback picks it by name."""
    register_attack("test_zero_start")(_zero_start_pgd)
    register_attack("test_zero_start")(_zero_start_pgd)  # the same function again: a no-op
    assert registered_attacks()["pgd"] is pgd and get_attack("test_zero_start") is _zero_start_pgd
    rec, rec_default = Recorder(), Recorder()
    cb = FastATCallback(eps=EPS, alpha=EPS / 4, ramp_steps=0, attack="test_zero_start")
    fit([cb, rec], max_steps=2)
    assert _zero_start_pgd.calls == 2  # type: ignore[attr-defined]
    fit([FastATCallback(eps=EPS, alpha=EPS / 4, ramp_steps=0), rec_default], max_steps=2)
    clean = clean_views()[0]["third"]
    # from 0, one step of alpha = eps/4; the default's random start reaches (nearly) the whole eps-ball
    assert 0 < float((rec.views[0]["third"] - clean).abs().max()) <= EPS / 4 + 1e-6
    assert float((rec_default.views[0]["third"] - clean).abs().max()) > EPS / 2
    assert "'attack': 'test_zero_start'" in cb.state_key and "'attack': 'pgd'" in FastATCallback().state_key
    with pytest.raises(ValueError, match=r"attack: expected one of \['pgd', .*'test_zero_start'.*got 'mifgsm'"):
        FastATCallback(attack="mifgsm")
    with pytest.raises(ValueError, match="register_attack: 'pgd' is already registered by pgd"):
        register_attack("pgd")(_zero_start_pgd)
    with pytest.raises(ValueError, match="register_attack: expected a non-empty name, got ''"):
        register_attack("")
    with pytest.raises(TypeError, match="register_attack: expected a function, got 3"):
        register_attack("three")(3)  # type: ignore[arg-type]


def test_eps_ramp_and_prob() -> None:
    rec = Recorder()
    cb = FastATCallback(eps=EPS, ramp_steps=4, alpha=2 * EPS)
    fit([cb, rec], max_steps=6, n=24)
    cleans = clean_views(24)
    for t, (seen, clean) in enumerate(zip(rec.views, cleans, strict=False)):
        dmax = float((seen["third"] - clean["third"]).abs().max())
        target = EPS * min(1.0, t / 4)
        assert abs(dmax - target) < 1e-6, (t, dmax, target)
    assert cb.eps_at(2)["third"] == pytest.approx(EPS / 2)
    half = FastATCallback(prob=0.5, schedule_seed=7)
    frac = sum(half.is_active(t) for t in range(2000)) / 2000
    assert abs(frac - 0.5) < 0.03
    # inactive steps leave the batch alone
    rec2 = Recorder()
    never = FastATCallback(eps=EPS, ramp_steps=0, prob=0.0)
    fit([never, rec2], max_steps=2)
    assert all(torch.equal(s["third"], c["third"]) for s, c in zip(rec2.views, clean_views(), strict=False))


def test_logged_metrics() -> None:
    cb = FastATCallback(eps={"third": EPS, "wrist": EPS / 2}, ramp_steps=0, log_clean_loss=True)
    _, trainer = fit([cb], max_steps=2, accumulate_grad_batches=2, log_every_n_steps=1)
    m = trainer.callback_metrics
    for key in [
        "train/at/active",
        "train/at/eps",
        "train/at/eps/third",
        "train/at/eps/wrist",
        "train/at/adv_loss",
        "train/at/clean_loss",
        "train/at/delta_linf/third",
        "train/at/delta_l2/wrist",
    ]:
        assert key in m, key
    assert float(m["train/at/eps"]) == pytest.approx(EPS)
    assert float(m["train/at/delta_linf/wrist"]) <= EPS / 2 + 1e-6
    # adv_loss is the training loss on the perturbed batch (un-normalised from the accumulation)
    assert float(m["train/at/adv_loss"]) == pytest.approx(float(m["train/loss"]), rel=1e-6)
    _, trainer = fit([FastATCallback(eps=EPS)], max_steps=1, log_every_n_steps=1)
    assert "train/at/clean_loss" not in trainer.callback_metrics and "train/at/eps" in trainer.callback_metrics
    # nothing is computed or logged on steps the trainer does not log
    model, trainer = fit(
        [FastATCallback(eps=EPS, ramp_steps=0, log_clean_loss=True)], max_steps=3, log_every_n_steps=100
    )
    assert not any(k.startswith("train/at/") for k in trainer.callback_metrics)
    assert model.loss_calls == 2 * 3  # attack + training step, no clean-loss forward


def test_guard_logs_and_warns(tmp_path: Path) -> None:
    from lightning.pytorch.loggers import CSVLogger

    cb = FastATCallback(eps=EPS, alpha=EPS / 4, ramp_steps=0, guard_every_n_steps=2, guard_steps=5, guard_ratio=1.0)
    csv = CSVLogger(tmp_path, name="run", version=0)
    with pytest.warns(UserWarning, match="catastrophic overfitting suspected"):
        model, _ = fit([cb], max_steps=3, accumulate_grad_batches=2, n=24, logger=csv, log_every_n_steps=1)
    assert cb.last_guard is not None
    g = cb.last_guard
    assert g["guard_pgd_loss"] > g["guard_clean_loss"]
    assert g["guard_gap"] == pytest.approx(g["guard_pgd_loss"] - g["guard_fgsm_loss"])
    # guard at steps 0 and 2 (once per optimiser step, not per micro-batch): 3 evaluations + PGD-5 each
    assert model.loss_calls == 2 * 6 + 2 * (3 + 5)
    rows = (tmp_path / "run" / "version_0" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert "train/at/guard_gap" in header and "train/at/guard_efficiency" in header
    col = header.index("train/at/guard_gap")
    assert sum(1 for r in rows[1:] if r.split(",")[col] != "") == 2
    # with prob < 1 the check runs at the first adversarial step from each multiple of N on
    sparse = FastATCallback(eps=EPS, ramp_steps=0, prob=0.5, schedule_seed=1, guard_every_n_steps=4, guard_ratio=0.0)
    active = [sparse.is_active(t) for t in range(12)]
    assert not active[0]  # a multiple of N that is not adversarial: the check moves to the next active step
    expected = sorted({next(t for t in range(m, 12) if active[t]) for m in (0, 4, 8) if any(active[m:])})
    seen: list[int] = []
    real_run_guard = sparse._run_guard

    def spy(trainer: L.Trainer, *args: Any) -> None:
        seen.append(trainer.global_step)
        real_run_guard(trainer, *args)

    sparse._run_guard = spy  # type: ignore[method-assign]
    fit([sparse], max_steps=12, n=48)
    assert seen == expected and len(seen) >= 2
    quiet = FastATCallback(eps=EPS, ramp_steps=0, guard_every_n_steps=1, guard_steps=5, guard_ratio=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        ignore_lightning_noise()
        fit([quiet], max_steps=2)


def test_loss_scale_from_grad_scaler() -> None:
    class Scaler:
        def get_scale(self) -> float:
            return 1024.0

    class Plugin:
        scaler = Scaler()

    class T:
        precision_plugin = Plugin()

    assert FastATCallback()._loss_scale(T()) == 1024.0  # type: ignore[arg-type]
    T.precision_plugin = object()  # type: ignore[assignment]
    assert FastATCallback()._loss_scale(T()) == 1.0  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------- resume


class NoRestore(FastATCallback):
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:  # forgets its counter
        pass


@pytest.mark.parametrize("cls", [FastATCallback, NoRestore])
def test_resume_reproduces_perturbations(tmp_path: Path, cls: type) -> None:
    kw = dict(eps=EPS, alpha=EPS / 2, ramp_steps=3, seed=11)  # alpha < 2 eps: the random start matters
    full = Recorder()
    fit([FastATCallback(**kw), full], max_epochs=2, max_steps=-1, n=12)
    assert len(full.views) == 6

    first = Recorder()
    _, trainer = fit([cls(**kw), first], max_epochs=1, max_steps=-1, n=12)
    ckpt = tmp_path / "epoch1.ckpt"
    trainer.save_checkpoint(ckpt)
    second = Recorder()
    L.seed_everything(0, verbose=False)
    trainer = L.Trainer(callbacks=[cls(**kw), second], **trainer_kwargs(max_epochs=2))
    trainer.fit(ToyPolicy(), toy_loader(n=12), ckpt_path=str(ckpt))
    resumed = first.views + second.views
    same = all(torch.equal(a[v], b[v]) for a, b in zip(full.views, resumed, strict=True) for v in a)
    assert same == (cls is FastATCallback)


def test_state_dict_defaults() -> None:
    cb = FastATCallback(seed=3, prob=0.75)
    cb.load_state_dict({})  # an old checkpoint without our keys
    assert cb.state_dict()["batches_seen"] == 0 and cb.seed == 3 and cb.schedule == StepSchedule(0.75)
    cb.load_state_dict({"batches_seen": 7, "seed": 5, "guard_next": 20})
    assert cb.state_dict() == {"version": 1, "batches_seen": 7, "seed": 5, "guard_next": 20, "schedule": [0.75, 0.0]}
    cb.load_state_dict({"schedule": [0.5, 0.25]})  # a window changed by CollapseAlarm during the run
    assert cb.schedule == StepSchedule(0.5, 0.25) and cb.state_dict()["schedule"] == [0.5, 0.25]


def test_state_key_tells_instances_apart() -> None:
    third, wrist = FastATCallback(views="third", eps=2 / 255), FastATCallback(views="wrist", eps=1 / 255)
    assert len({third.state_key, wrist.state_key, FastATCallback().state_key}) == 3
    assert FastATCallback(norm="l2", eps=1 / 255).state_key != FastATCallback(eps=1 / 255).state_key
    assert FastATCallback(name="a").state_key != FastATCallback(name="b").state_key
    assert FastATCallback(ramp_steps=3).state_key == FastATCallback().state_key  # not what tells them apart
    # the key is the constructor's: it does not move when the alarm changes the window
    cb = FastATCallback(prob=0.75)
    key = cb.state_key
    cb.load_state_dict({"schedule": [0.5, 0.0]})
    assert cb.state_key == key


def test_two_instances_log_apart_and_warn_when_they_would_collide() -> None:
    third = FastATCallback(views="third", eps=EPS, ramp_steps=0, name="third")
    wrist = FastATCallback(views="wrist", eps=EPS / 2, ramp_steps=0, name="wrist")
    _, trainer = fit([third, wrist], max_steps=1, log_every_n_steps=1)
    m = trainer.callback_metrics
    assert float(m["train/at/third/eps"]) == pytest.approx(EPS) and float(m["train/at/wrist/eps"]) == pytest.approx(
        EPS / 2
    )
    assert float(m["train/at/wrist/delta_linf/wrist"]) <= EPS / 2 + 1e-6 and "train/at/eps" not in m
    with pytest.warns(UserWarning, match=r"2 callbacks log their metrics as 'train/at/\.\.\.'"):
        fit([FastATCallback(views="third"), FastATCallback(views="wrist")], max_steps=1)


# ---------------------------------------------------------------------------------------------------- DDP


@pytest.mark.slow
def test_ddp_two_process_cpu(tmp_path: Path) -> None:
    """2-process gloo DDP: gradients equal a clean replay (no sync from the attack); random starts differ."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    script = Path(__file__).parent / "_toy.py"
    proc = subprocess.run(
        [sys.executable, str(script), "ddp", str(tmp_path)], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    for r in results:
        assert r["grad_diff"] == 0.0 and r["n_steps"] == 3 and r["n_batches"] == 6
        assert 0 < r["delta_linf"] <= EPS + 1e-6
    assert results[0]["delta"] != results[1]["delta"]
