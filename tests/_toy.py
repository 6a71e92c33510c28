"""Tiny two-camera policies and data implementing the ``lightning_vrob`` protocol, shared by tests and benchmarks.

:class:`ToyPolicy` has one small conv encoder per view and an MLP head regressing an action chunk; its
``training_step`` calls ``self.action_loss(batch)``, which is all the callbacks need. Everything is float32 and
deterministic on the CPU. :func:`toy_loader` builds a fixed dataset of batch dicts following the batch
contract. :class:`PooledViewData` (two cameras seeing one state) and :class:`PooledLinearPolicy` (a linear policy
that may ignore a view by construction) are the fixtures of the view-reliance tests; :class:`NoProtocolModule`
lacks the protocol. Test modules import these from here, never from each other. Running this file
(``python tests/_toy.py ddp OUT_DIR``) executes the 2-process CPU DDP gradient
hygiene check used by ``tests/test_fast_at.py`` (Lightning's subprocess launcher re-runs the script per rank).
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset
from typing_extensions import override

VIEWS = ("third", "wrist")


class ToyPolicy(L.LightningModule):
    """Two conv encoders (one per view) + MLP head; L1 loss on the action chunk.

    Args:
        image_size: H = W of the views.
        width: channels of the encoders.
        chunk_len, action_dim: T and A of the action chunk.
        dropout: dropout in the head (0 = deterministic).
        batchnorm: add a BatchNorm2d to each encoder (to test that attacks leave running stats alone).
        use_views: views the policy looks at (others are ignored: their gradient is None).
        lr: SGD learning rate.
    """

    def __init__(
        self,
        image_size: int = 16,
        width: int = 8,
        chunk_len: int = 4,
        action_dim: int = 3,
        dropout: float = 0.0,
        batchnorm: bool = False,
        use_views: tuple[str, ...] = VIEWS,
        lr: float = 0.05,
    ) -> None:
        super().__init__()
        self.chunk_len, self.action_dim, self.lr, self.use_views = chunk_len, action_dim, lr, tuple(use_views)

        def encoder() -> nn.Module:
            layers: list[nn.Module] = [nn.Conv2d(3, width, 3, stride=2, padding=1)]
            if batchnorm:
                layers.append(nn.BatchNorm2d(width))
            layers += [nn.GELU(), nn.Conv2d(width, width, 3, stride=2, padding=1), nn.GELU()]
            layers += [nn.AdaptiveAvgPool2d(2), nn.Flatten()]
            return nn.Sequential(*layers)

        self.encoders = nn.ModuleDict({v: encoder() for v in VIEWS})
        self.head = nn.Sequential(
            nn.Linear(len(VIEWS) * width * 4, 32),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(32, chunk_len * action_dim),
        )
        self.autocast_seen: list[bool] = []  # torch.is_autocast_enabled at each action_loss call
        self.training_seen: list[bool] = []  # self.training at each action_loss call
        self.loss_calls = 0

    def features(self, views: dict[str, Tensor]) -> Tensor:
        feats = []
        for v in VIEWS:
            f = self.encoders[v](views[v])
            feats.append(f if v in self.use_views else torch.zeros_like(f).detach())
        return torch.cat(feats, dim=1)

    def action_loss(self, batch: dict[str, Any]) -> Tensor:
        x = batch["views"]["third"]
        self.autocast_seen.append(torch.is_autocast_enabled(x.device.type))
        self.training_seen.append(self.training)
        self.loss_calls += 1
        pred = self.head(self.features(batch["views"])).view(-1, self.chunk_len, self.action_dim)
        return (pred.float() - batch["actions"]).abs().mean()

    def predict_action_chunk(self, views: dict[str, Tensor], instruction: list[str], proprio: Tensor | None = None):
        with torch.no_grad():
            return self.head(self.features(views)).view(-1, self.chunk_len, self.action_dim)

    @override
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        loss = self.action_loss(batch)
        self.log("train/loss", loss, batch_size=len(batch["instruction"]))
        return loss

    @override
    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=self.lr)


class NoProtocolModule(L.LightningModule):
    """A LightningModule with neither ``action_loss`` nor ``predict_action_chunk`` (to test the callbacks' error);
    it trains and validates on contract batches."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 1)

    @override
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        return self.lin(batch["views"]["third"].mean(dim=(2, 3))).mean()

    @override
    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        pass

    @override
    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


class ToyDataset(Dataset):
    """``n`` fixed samples (seeded) following the batch contract."""

    def __init__(self, n: int = 16, image_size: int = 16, chunk_len: int = 4, action_dim: int = 3, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.third = torch.rand(n, 3, image_size, image_size, generator=g)
        self.wrist = torch.rand(n, 3, image_size, image_size, generator=g)
        self.actions = torch.randn(n, chunk_len, action_dim, generator=g)
        self.proprio = torch.randn(n, 8, generator=g)
        self.instruction = [f"task {i % 3}" for i in range(n)]

    def __len__(self) -> int:
        return len(self.instruction)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {
            "views": {"third": self.third[i], "wrist": self.wrist[i]},
            "instruction": self.instruction[i],
            "actions": self.actions[i],
            "proprio": self.proprio[i],
        }


def ignore_lightning_noise() -> None:
    """Ignore the two warnings every tiny fit raises (few DataLoader workers; a torch pytree deprecation inside
    Lightning), in the current warning filters."""
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*LeafSpec.*")


def toy_loader(n: int = 16, batch_size: int = 4, image_size: int = 16, seed: int = 0, **kw: Any) -> DataLoader:
    """A non-shuffled DataLoader over :class:`ToyDataset` (dict batches, list of instructions)."""
    return DataLoader(ToyDataset(n, image_size=image_size, seed=seed, **kw), batch_size=batch_size, shuffle=False)


def toy_batch(batch_size: int = 4, image_size: int = 16, seed: int = 0) -> dict[str, Any]:
    """One collated batch."""
    return next(iter(toy_loader(batch_size, batch_size, image_size, seed)))


POOLED_CHUNK, POOLED_ADIM = 2, 3  # T and A of the pooled fixtures' action chunks


def pooled_true_weight() -> Tensor:
    """The (POOLED_CHUNK * POOLED_ADIM, 3) matrix mapping the pooled data's state to its actions (seeded)."""
    g = torch.Generator().manual_seed(0)
    return torch.randn(POOLED_CHUNK * POOLED_ADIM, 3, generator=g)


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
        noise = 0.05 * torch.randn(n, POOLED_CHUNK, POOLED_ADIM, generator=g)
        self.actions = (state.flatten(1) @ pooled_true_weight().T).view(n, POOLED_CHUNK, POOLED_ADIM) + noise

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
        w = pooled_true_weight() / len(use_views)
        self.w = nn.ParameterDict({v: nn.Parameter(w.clone()) for v in ("third", "wrist")})
        self.use = {v: float(v in use_views) for v in ("third", "wrist")}
        self.lr = lr

    def _pred(self, views: dict[str, Tensor]) -> Tensor:
        out = sum(self.use[v] * views[v].mean(dim=(2, 3)) @ self.w[v].T for v in ("third", "wrist"))
        return out.view(-1, POOLED_CHUNK, POOLED_ADIM)

    def action_loss(self, batch: dict[str, Any], reduction: str = "mean") -> Tensor:
        per = (self._pred(batch["views"]) - batch["actions"]).pow(2).flatten(1).mean(1)
        return per if reduction == "none" else per.mean()

    def predict_action_chunk(self, views: dict[str, Tensor], instruction: list[str], proprio: Tensor | None = None):
        with torch.no_grad():
            return self._pred(views)

    @override
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        return self.action_loss(batch)

    @override
    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self.log("val/loss", self.action_loss(batch), batch_size=len(batch["instruction"]))

    @override
    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=self.lr)


def trainer_kwargs(tmp_path: Path | str | None = None, **kw: Any) -> dict[str, Any]:
    """Quiet CPU Trainer arguments for tests."""
    out: dict[str, Any] = dict(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        deterministic=True,
    )
    if tmp_path is not None:
        out["default_root_dir"] = str(tmp_path)
    out.update(kw)
    return out


class Recorder(Callback):
    """Records, per micro-batch, the views that reach ``training_step``, and per optimiser step the parameter
    gradients right before ``optimizer.step`` (after any DDP all-reduce). Put it after the callbacks under test.
    """

    def __init__(self) -> None:
        self.views: list[dict[str, Tensor]] = []
        self.grads: list[dict[str, Tensor]] = []
        self.batch_keys: list[dict[str, Any]] = []

    @override
    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int):
        self.views.append({k: v.detach().clone() for k, v in batch["views"].items()})
        self.batch_keys.append({k: v for k, v in batch.items() if k != "views"})

    @override
    def on_before_optimizer_step(self, trainer: L.Trainer, pl_module: L.LightningModule, optimizer: Any) -> None:
        self.grads.append({n: p.grad.detach().clone() for n, p in pl_module.named_parameters() if p.grad is not None})


class Replay(Callback):
    """Replaces the views of micro-batch ``k`` by ``views[k]`` (a clean run on recorded perturbed inputs)."""

    def __init__(self, views: list[dict[str, Tensor]]) -> None:
        self.recorded = views
        self.k = 0

    @override
    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int):
        batch["views"] = {n: t.clone() for n, t in self.recorded[self.k].items()}
        self.k += 1


def max_grad_diff(a: list[dict[str, Tensor]], b: list[dict[str, Tensor]]) -> float:
    """Largest absolute difference between two recorded gradient sequences (inf if their structure differs)."""
    if len(a) != len(b) or not a:
        return float("inf")
    diff = 0.0
    for ga, gb in zip(a, b, strict=True):
        if ga.keys() != gb.keys():
            return float("inf")
        for n in ga:
            diff = max(diff, float((ga[n] - gb[n]).abs().max()))
    return diff


def _ddp_main(out_dir: str) -> None:  # pragma: no cover - runs in subprocesses
    """2-process CPU DDP: FastAT run vs a clean replay of its perturbed inputs; write per-rank results.

    Both ranks see the same batches (``use_distributed_sampler=False``), so any difference between their
    perturbations comes from the random starts, which must differ across ranks.
    """
    from lightning_vrob.callbacks.fast_at import FastATCallback

    torch.set_num_threads(1)
    common = trainer_kwargs(
        out_dir, devices=2, strategy="ddp", max_steps=3, accumulate_grad_batches=2, use_distributed_sampler=False
    )

    def fit(callbacks: list[Callback]) -> None:
        L.seed_everything(0, workers=True)
        trainer = L.Trainer(callbacks=callbacks, **common)
        trainer.fit(ToyPolicy(), toy_loader(n=24, batch_size=3))

    rec_at = Recorder()
    fit([FastATCallback(eps=8 / 255, ramp_steps=0, alpha=4 / 255), rec_at])
    rec_clean = Recorder()
    fit([Replay(rec_at.views), rec_clean])
    rank = int(os.environ.get("LOCAL_RANK", "0"))
    data = ToyDataset(24)
    delta = rec_at.views[0]["third"] - data.third[:3]
    result = {
        "rank": rank,
        "grad_diff": max_grad_diff(rec_at.grads, rec_clean.grads),
        "n_steps": len(rec_at.grads),
        "n_batches": len(rec_at.views),
        "delta_linf": float(delta.abs().max()),
        "delta": delta.flatten()[:64].tolist(),
    }
    Path(out_dir, f"rank{rank}.json").write_text(json.dumps(result))


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) == 3 and sys.argv[1] == "ddp":
        _ddp_main(sys.argv[2])
    else:
        raise SystemExit("usage: python tests/_toy.py ddp OUT_DIR")


class PooledViewDataModule(L.LightningDataModule):
    """:class:`PooledViewData` as a datamodule (for the command line, which takes a datamodule by class path)."""

    def __init__(self, n: int = 32, batch_size: int = 8) -> None:
        super().__init__()
        self.n, self.batch_size = n, batch_size

    @override
    def train_dataloader(self) -> DataLoader:
        return DataLoader(PooledViewData(self.n), batch_size=self.batch_size)

    @override
    def val_dataloader(self) -> DataLoader:
        return DataLoader(PooledViewData(self.n), batch_size=self.batch_size)
