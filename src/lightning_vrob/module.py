"""MultiViewVLAModule: a two-camera VLA policy as a LightningModule.

A backbone (a transformers VLM such as Qwen3.5 adapted with LoRA, or a small CNN) turns the two raw
[0, 1] camera views and the instruction into ``chunk_len`` action-query hidden states; an action head
(OFT-style L1 regression or PI-style flow matching) turns those into a normalised action chunk.

The module implements the small protocol every ``lightning_vrob`` callback relies on, so the callbacks
also work on your own LightningModule if it implements the same two methods:

- ``action_loss(batch) -> Tensor``: scalar training loss, differentiable w.r.t. ``batch["views"]``;
- ``predict_action_chunk(views, instruction, proprio=None) -> Tensor (B, T, A)`` in the env's action
  space (de-normalised with the statistics stored in the module and its checkpoints).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.utilities.types import OptimizerLRScheduler
from torch import Tensor, nn
from typing_extensions import override

from lightning_vrob.batch import VIEW_NAMES, validate_batch, validate_views
from lightning_vrob.heads import build_head

TINY_QWEN = "tiny-qwen3.5"
SMALL_CNN = "cnn"
MOBILENET = "mobilenet"


def build_backbone(
    name: str,
    *,
    num_queries: int,
    image_size: int,
    lora: bool,
    lora_r: int,
    lora_alpha: int,
    lora_dropout: float,
    lora_targets: list[str] | None,
    lora_linear_attn: bool,
    hidden_size: int | None = None,
) -> tuple[nn.Module, list[str]]:
    """Build a backbone by name and apply LoRA where it is a transformers VLM.

    Args:
        name: ``"tiny-qwen3.5"`` (random tiny Qwen3.5 built offline with the real tokenizer), ``"cnn"``
            (:class:`~lightning_vrob.backbones.cnn.SmallCNNBackbone`), ``"mobilenet"`` (ImageNet-pretrained
            MobileNetV2 pair, :class:`~lightning_vrob.backbones.mobilenet.MobileNetBackbone`), or a local path / hub id of a
            Qwen3.5, Qwen3-VL or PaliGemma checkpoint.

    Returns:
        The backbone and the names of the modules LoRA wrapped (empty without LoRA).
    """
    if name == SMALL_CNN:
        from lightning_vrob.backbones.cnn import SmallCNNBackbone

        return SmallCNNBackbone(hidden_size=hidden_size or 128, num_queries=num_queries, image_size=image_size), []
    if name == MOBILENET:
        from lightning_vrob.backbones.mobilenet import MobileNetBackbone

        return MobileNetBackbone(hidden_size=hidden_size or 128, num_queries=num_queries, image_size=image_size), []
    if name == TINY_QWEN:
        from lightning_vrob.backbones.tiny import build_tiny_backbone

        backbone = build_tiny_backbone(num_queries=num_queries, image_size=image_size)
    else:
        from lightning_vrob.backbones.hf_vlm import HFVLMBackbone

        backbone = HFVLMBackbone.from_pretrained(name, image_size=image_size, num_queries=num_queries)
    matched: list[str] = []
    if lora:
        from lightning_vrob.backbones.lora import PAPER_TARGETS, apply_lora

        matched = apply_lora(
            backbone,
            r=lora_r,
            alpha=lora_alpha,
            dropout=lora_dropout,
            target_names=tuple(lora_targets) if lora_targets else PAPER_TARGETS,
            include_linear_attn=lora_linear_attn,
        )
    return backbone, matched


class MultiViewVLAModule(L.LightningModule):
    """Two-camera vision-language-action policy (backbone + action head) with the paper's optimisation.

    Args:
        backbone: ``"tiny-qwen3.5"``, ``"cnn"`` or a local path / hub id of a VLM checkpoint (Qwen3.5,
            Qwen3-VL, PaliGemma). Ignored when ``backbone_module`` is given.
        head: ``"oft"`` (L1 regression of the chunk, the paper's primary head) or ``"flow"`` (PI-style).
        chunk_len: action chunk length T (paper: 8).
        action_dim: action dimension A (LIBERO: 7).
        proprio_dim: proprio dimension P fed to the head; 0 disables proprio.
        image_size: the backbone's internal square input size (paper: 224 raw frames resized to 256).
        lora: adapt a transformers backbone with LoRA (paper: yes); its base weights are then frozen.
        lora_r, lora_alpha, lora_dropout: LoRA rank / alpha / dropout (paper: 32 / 64 / 0.05).
        lora_targets: module names to wrap (None: the paper's 11 names, anchored so that the vision
            patch-embedding Conv3d is excluded).
        lora_linear_attn: also wrap Qwen3.5's Gated-DeltaNet projections (not in the paper's list).
        lr_backbone: learning rate of the LoRA/backbone parameters (paper: 1e-4).
        lr_head: learning rate of the action head (paper: 2e-5).
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up optimiser steps (paper: 300), then cosine decay to 0 at the run's end.
        action_stats: action normalisation statistics as a dict (see
            :class:`lightning_vrob.data.stats.ActionStats`); if None they are taken from the datamodule's
            ``action_stats`` at fit start, and they are saved in every checkpoint.
        hidden_size: width of the ``"cnn"`` backbone (ignored for VLMs).
        head_mlp_dim: width of the head's MLP.
        validate_batches: run :func:`~lightning_vrob.batch.validate_batch` on every training batch.
        backbone_module: an already-built backbone (``forward(views, instruction) -> (B, T, H)`` with a
            ``hidden_size`` attribute); not saved in hyper-parameters.

    Example:
        >>> import torch
        >>> m = MultiViewVLAModule(backbone="cnn", image_size=64, hidden_size=32, head_mlp_dim=64)
        >>> batch = {"views": {"third": torch.rand(2, 3, 64, 64), "wrist": torch.rand(2, 3, 64, 64)},
        ...          "instruction": ["pick up the bowl", "open the drawer"], "actions": torch.zeros(2, 8, 7),
        ...          "proprio": torch.zeros(2, 8)}
        >>> m.action_loss(batch).ndim
        0
    """

    def __init__(
        self,
        backbone: str = TINY_QWEN,
        head: Literal["oft", "flow"] = "oft",
        chunk_len: int = 8,
        action_dim: int = 7,
        proprio_dim: int = 8,
        image_size: int = 256,
        lora: bool = True,
        lora_r: int = 32,
        lora_alpha: int = 64,
        lora_dropout: float = 0.05,
        lora_targets: list[str] | None = None,
        lora_linear_attn: bool = False,
        lr_backbone: float = 1e-4,
        lr_head: float = 2e-5,
        weight_decay: float = 0.0,
        warmup_steps: int = 300,
        action_stats: dict[str, Any] | None = None,
        hidden_size: int = 128,
        head_mlp_dim: int = 512,
        validate_batches: bool = True,
        backbone_module: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if head not in ("oft", "flow"):
            raise ValueError(f"head: expected 'oft' or 'flow', got {head!r}")
        for name, val in (("chunk_len", chunk_len), ("action_dim", action_dim), ("image_size", image_size)):
            if not isinstance(val, int) or val < 1:
                raise ValueError(f"{name}: expected a positive int, got {val!r}")
        if proprio_dim < 0:
            raise ValueError(f"proprio_dim: expected >= 0, got {proprio_dim!r}")
        if lr_backbone <= 0 or lr_head <= 0:
            raise ValueError(f"lr_backbone/lr_head: expected > 0, got {lr_backbone!r}/{lr_head!r}")
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps: expected >= 0, got {warmup_steps!r}")
        self.save_hyperparameters(ignore=["backbone_module"])
        if backbone_module is not None:
            self.backbone, self.lora_modules = backbone_module, []
        else:
            self.backbone, self.lora_modules = build_backbone(
                backbone,
                num_queries=chunk_len,
                image_size=image_size,
                lora=lora,
                lora_r=lora_r,
                lora_alpha=lora_alpha,
                lora_dropout=lora_dropout,
                lora_targets=lora_targets,
                lora_linear_attn=lora_linear_attn,
                hidden_size=hidden_size,
            )
        self.head = build_head(
            head,
            hidden_size=int(self.backbone.hidden_size),
            chunk_len=chunk_len,
            action_dim=action_dim,
            proprio_dim=proprio_dim,
            mlp_dim=head_mlp_dim,
        )
        self.action_stats: dict[str, Any] | None = action_stats

    # ------------------------------------------------------------------ protocol
    def encode(self, views: dict[str, Tensor], instruction: list[str]) -> Tensor:
        """Backbone action-query hidden states (B, chunk_len, hidden)."""
        return self.backbone({v: views[v] for v in VIEW_NAMES}, list(instruction))

    def _proprio(self, proprio: Tensor | None) -> Tensor | None:
        return proprio if self.hparams.proprio_dim else None

    def action_loss(self, batch: dict[str, Any], reduction: Literal["mean", "none"] = "mean") -> Tensor:
        """Action loss of a batch (scalar, or (B,) with ``reduction="none"``), differentiable w.r.t. the views."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction: expected 'mean' or 'none', got {reduction!r}")
        hidden = self.encode(batch["views"], batch["instruction"])
        return self.head.loss(hidden, batch["actions"], self._proprio(batch.get("proprio")), reduction=reduction)

    @torch.no_grad()
    def predict_action_chunk(
        self, views: dict[str, Tensor], instruction: list[str], proprio: Tensor | None = None
    ) -> Tensor:
        """Predict an action chunk (B, T, A) in the env's action space (de-normalised)."""
        b = validate_views(views)
        if len(instruction) != b:
            raise ValueError(f"instruction: expected {b} strings, got {len(instruction)}")
        if self.hparams.proprio_dim and proprio is None:
            raise ValueError(f"proprio: this policy was trained with proprio of dim {self.hparams.proprio_dim}")
        was_training = self.training
        self.eval()
        try:
            dev = self.device
            views = {k: v.to(dev, torch.float32) for k, v in views.items()}
            p = proprio.to(dev, torch.float32) if proprio is not None else None
            hidden = self.encode(views, instruction)
            chunk = self.head.predict(hidden, self._proprio(p)).float()
        finally:
            self.train(was_training)
        return self.unnormalize_actions(chunk)

    # ------------------------------------------------------------------ normalisation
    def _stats(self):
        if self.action_stats is None:
            return None
        from lightning_vrob.data.stats import ActionStats

        return ActionStats.from_dict(self.action_stats)

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        """Map normalised actions back to the env's action space (identity without stored statistics)."""
        stats = self._stats()
        return actions if stats is None else stats.unnormalize(actions)

    @override
    def on_fit_start(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        stats = getattr(dm, "action_stats", None) if dm is not None else None
        if self.action_stats is None and stats is not None:
            self.action_stats = stats.to_dict() if hasattr(stats, "to_dict") else dict(stats)

    @override
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["vrob_action_stats"] = self.action_stats

    @override
    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.action_stats = checkpoint.get("vrob_action_stats", self.action_stats)

    # ------------------------------------------------------------------ Lightning hooks
    def _check(self, batch: dict[str, Any]) -> None:
        if self.hparams.validate_batches:
            validate_batch(
                batch,
                chunk_len=self.hparams.chunk_len,
                action_dim=self.hparams.action_dim,
                proprio_dim=self.hparams.proprio_dim or None,
            )

    @override
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        self._check(batch)
        loss = self.action_loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["instruction"]))
        return loss

    @override
    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        self._check(batch)
        loss = self.action_loss(batch)
        self.log("val/loss", loss, prog_bar=True, batch_size=len(batch["instruction"]), sync_dist=True)
        return loss

    def parameter_groups(self) -> list[dict[str, Any]]:
        """AdamW groups: trainable backbone (LoRA) parameters at ``lr_backbone``, the head at ``lr_head``."""
        backbone = [p for p in self.backbone.parameters() if p.requires_grad]
        head = [p for p in self.head.parameters() if p.requires_grad]
        groups = [{"params": head, "lr": self.hparams.lr_head, "name": "head"}]
        if backbone:
            groups.insert(0, {"params": backbone, "lr": self.hparams.lr_backbone, "name": "backbone"})
        return groups

    @override
    def configure_optimizers(self) -> OptimizerLRScheduler:
        opt = torch.optim.AdamW(self.parameter_groups(), weight_decay=self.hparams.weight_decay)
        total = max(int(self.trainer.estimated_stepping_batches), 1) if self._trainer is not None else 1
        warmup = min(self.hparams.warmup_steps, max(total - 1, 0))
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: cosine_with_warmup(step, warmup, total))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "name": "lr"}}

    def num_trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


def cosine_with_warmup(step: int, warmup: int, total: int) -> float:
    """LR multiplier: linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(max(step - warmup, 0) / max(total - warmup, 1), 1.0)
    return 0.5 * (1.0 + math.cos(math.pi * progress))
