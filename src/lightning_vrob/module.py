"""MultiViewVLAModule: a two-camera VLA policy as a LightningModule.

A backbone (a transformers VLM such as Qwen3.5 adapted with LoRA, or a small CNN) turns the two raw
[0, 1] camera views and the instruction into ``chunk_len`` action-query hidden states; an action head
(OFT-style L1 regression or PI-style flow matching) turns those into a normalised action chunk.

The module implements the small protocol every ``lightning_vrob`` callback relies on, so the callbacks
also work on your own LightningModule if it implements the same two methods:

- ``action_loss(batch) -> Tensor``: scalar training loss, differentiable w.r.t. ``batch["views"]``;
- ``predict_action_chunk(views, instruction, proprio=None) -> Tensor (B, T, A)`` in the env's action
  space (de-normalised with the statistics stored in the module and its checkpoints).

Lean checkpoints: by default a Lightning checkpoint of the module leaves out the frozen base (every parameter
with ``requires_grad=False``, e.g. a LoRA-adapted VLM's 0.8B base weights) and keeps what training changes
(LoRA, head, trainable backbone parts, buffers such as BatchNorm statistics, the action statistics, optimiser
and scheduler state) plus a SHA-256 fingerprint of the omitted tensors. The frozen base is rebuilt from the
hyper-parameters (backbone name/path and config) when the checkpoint is loaded
(``MultiViewVLAModule.load_from_checkpoint`` or ``Trainer.fit(ckpt_path=...)``), and a base whose fingerprint
differs is refused with :class:`LeanCheckpointError`. ``lean_checkpoint=False`` keeps full checkpoints. Checkpoints
hold only tensors and plain values: ``load_from_checkpoint`` reads them with ``weights_only=True`` (the recipes and
``vrob fit``/``validate`` pass it to ``Trainer.fit``/``validate`` too).
"""

from __future__ import annotations

import hashlib
import math
from typing import Any, Literal, Self

import lightning as L
import torch
from lightning.pytorch.utilities.model_helpers import _restricted_classmethod
from lightning.pytorch.utilities.types import OptimizerLRScheduler
from torch import Tensor, nn
from typing_extensions import override

from lightning_vrob.backbones.lora import PAPER_TARGETS, LoraSpec
from lightning_vrob.batch import VIEW_NAMES, validate_batch, validate_views
from lightning_vrob.heads import get_head

TINY_QWEN = "tiny-qwen3.5"
SMALL_CNN = "cnn"
MOBILENET = "mobilenet"

LEAN_KEY = "vrob_lean"
"""Checkpoint entry describing what a lean checkpoint left out (absent from full checkpoints)."""


class LeanCheckpointError(RuntimeError):
    """A lean checkpoint cannot be completed: the module's frozen base is not the one it was saved with."""


def frozen_state_keys(module: nn.Module) -> list[str]:
    """``state_dict`` keys of ``module``'s frozen parameters (``requires_grad=False``), tied copies included."""
    return [name for name, p in module.named_parameters(remove_duplicate=False) if not p.requires_grad]


def fingerprint_tensors(tensors: dict[str, Tensor]) -> str:
    """SHA-256 over the names, shapes, dtypes and exact bytes of ``tensors`` (device independent).

    The frozen base of a 0.8B model is hashed in ~2-4 s on a CPU; :class:`MultiViewVLAModule` computes it once
    per run (it is cached until a frozen tensor is modified in place) and once when a lean checkpoint is loaded.
    """
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach()
        h.update(f"{name}|{tuple(t.shape)}|{t.dtype}\n".encode())
        # raw bytes, whatever the dtype (bf16 has no numpy dtype): a uint8 view of the contiguous CPU copy
        h.update(t.cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


def build_backbone(
    name: str,
    *,
    num_queries: int,
    image_size: int,
    lora: LoraSpec | None,
    hidden_size: int | None = None,
) -> tuple[nn.Module, list[str]]:
    """Build a backbone by name and apply LoRA where it is a transformers VLM.

    Args:
        name: ``"tiny-qwen3.5"`` (random tiny Qwen3.5 built offline with the real tokenizer), ``"cnn"``
            (:class:`~lightning_vrob.backbones.cnn.SmallCNNBackbone`), ``"mobilenet"`` (ImageNet-pretrained
            MobileNetV2 pair, :class:`~lightning_vrob.backbones.mobilenet.MobileNetBackbone`), another name given
            to :func:`~lightning_vrob.backbones.register_backbone`, or a local path / hub id of a Qwen3.5, Qwen3-VL
            or PaliGemma checkpoint.
        num_queries, image_size: the backbone's action queries and internal input size.
        lora: the LoRA to put on a transformers VLM (None: none); registered backbones take no LoRA.
        hidden_size: width of a registered backbone (None: 128); a VLM has its own.

    Returns:
        The backbone and the names of the modules LoRA wrapped (empty without LoRA).
    """
    from lightning_vrob.backbones import registered_backbones

    factory = registered_backbones().get(name)
    if factory is not None:  # "cnn", "mobilenet" and backbones registered with register_backbone (no LoRA)
        return factory(hidden_size=hidden_size or 128, num_queries=num_queries, image_size=image_size), []
    if name == TINY_QWEN:
        from lightning_vrob.backbones.tiny import build_tiny_backbone

        backbone = build_tiny_backbone(num_queries=num_queries, image_size=image_size)
    else:
        from lightning_vrob.backbones.hf_vlm import HFVLMBackbone

        backbone = HFVLMBackbone.from_pretrained(name, image_size=image_size, num_queries=num_queries)
    return backbone, ([] if lora is None else lora.apply(backbone))


class MultiViewVLAModule(L.LightningModule):
    """Two-camera vision-language-action policy (backbone + action head) with the paper's optimisation.

    Args:
        backbone: ``"tiny-qwen3.5"``, ``"cnn"`` or a local path / hub id of a VLM checkpoint (Qwen3.5,
            Qwen3-VL, PaliGemma). Ignored when ``backbone_module`` is given.
        head: ``"oft"`` (L1 regression of the chunk, the paper's primary head), ``"flow"`` (PI-style) or another
            name given to :func:`~lightning_vrob.heads.register_head`.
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
            ``hidden_size`` attribute); not saved in hyper-parameters (pass it again to ``load_from_checkpoint``).
        lean_checkpoint: leave the frozen base out of Lightning checkpoints (see the module docstring); False
            saves every tensor. A backbone without frozen parameters (``"cnn"``, ``"mobilenet"`` fully
            trainable) gives the same checkpoint either way.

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
        head: str = "oft",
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
        lean_checkpoint: bool = True,
    ) -> None:
        super().__init__()
        head_factory = get_head(head)  # fails first (and names the registered heads) on an unknown head
        for name, val in (("chunk_len", chunk_len), ("action_dim", action_dim), ("image_size", image_size)):
            if not isinstance(val, int) or val < 1:
                raise ValueError(f"{name}: expected a positive int, got {val!r}")
        if proprio_dim < 0:
            raise ValueError(f"proprio_dim: expected >= 0, got {proprio_dim!r}")
        if lr_backbone <= 0 or lr_head <= 0:
            raise ValueError(f"lr_backbone/lr_head: expected > 0, got {lr_backbone!r}/{lr_head!r}")
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps: expected >= 0, got {warmup_steps!r}")
        if not isinstance(lean_checkpoint, bool):
            raise ValueError(f"lean_checkpoint: expected a bool, got {lean_checkpoint!r}")
        self.save_hyperparameters(ignore=["backbone_module"])
        if backbone_module is not None:
            self.backbone, self.lora_modules = backbone_module, []
        else:
            spec = LoraSpec(
                r=lora_r,
                alpha=lora_alpha,
                dropout=lora_dropout,
                target_names=tuple(lora_targets) if lora_targets else PAPER_TARGETS,
                include_linear_attn=lora_linear_attn,
            )
            self.backbone, self.lora_modules = build_backbone(
                backbone,
                num_queries=chunk_len,
                image_size=image_size,
                lora=spec if lora else None,
                hidden_size=hidden_size,
            )
        self.head = head_factory(
            hidden_size=int(self.backbone.hidden_size),
            chunk_len=chunk_len,
            action_dim=action_dim,
            proprio_dim=proprio_dim,
            mlp_dim=head_mlp_dim,
        )
        self.action_stats: dict[str, Any] | None = action_stats
        self._base_fingerprint: tuple[tuple[Any, ...], str] | None = None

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

    # ------------------------------------------------------------------ checkpoints
    @_restricted_classmethod
    def load_from_checkpoint(
        cls,
        checkpoint_path: Any,
        map_location: Any = None,
        hparams_file: Any = None,
        strict: bool | None = None,
        weights_only: bool | None = True,
        **kwargs: Any,
    ) -> Self:
        """:meth:`lightning.pytorch.LightningModule.load_from_checkpoint`, with ``weights_only=True`` by default:
        the checkpoint is read with ``torch.load(..., weights_only=True)``, which never runs pickled code (the
        module's checkpoints hold only tensors and plain values). Give ``weights_only=False`` only for a trusted
        checkpoint that needs it."""
        return super().load_from_checkpoint(
            checkpoint_path,
            map_location=map_location,
            hparams_file=hparams_file,
            strict=strict,
            weights_only=weights_only,
            **kwargs,
        )

    def frozen_base_fingerprint(self, keys: list[str] | None = None) -> str:
        """SHA-256 of the frozen tensors (``keys``, default :func:`frozen_state_keys`), cached while unmodified."""
        own = self.state_dict()
        keys = frozen_state_keys(self) if keys is None else keys
        # in-place writes (load_state_dict, copy_) bump a tensor's _version, so this key notices them
        tag = tuple((k, own[k].data_ptr(), own[k]._version, str(own[k].device)) for k in keys)
        if self._base_fingerprint is None or self._base_fingerprint[0] != tag:
            self._base_fingerprint = (tag, fingerprint_tensors({k: own[k] for k in keys}))
        return self._base_fingerprint[1]

    @override
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["vrob_action_stats"] = self.action_stats
        if not self.hparams.get("lean_checkpoint", True):
            return
        state = checkpoint.get("state_dict", {})
        omit = [k for k in frozen_state_keys(self) if k in state]
        if not omit:  # nothing frozen: the lean checkpoint is the full one
            return
        checkpoint[LEAN_KEY] = {
            "version": 1,
            "omitted": omit,
            "fingerprint": self.frozen_base_fingerprint(omit),
            "omitted_numel": sum(int(state[k].numel()) for k in omit),
            "backbone": str(self.hparams.backbone) if self.hparams.get("backbone") is not None else None,
        }
        for k in omit:
            del state[k]

    def restore_frozen_base(self, checkpoint: dict[str, Any]) -> None:
        """Complete a lean checkpoint's ``state_dict`` in place with this module's frozen base, after checking it.

        A no-op for full checkpoints. Lightning calls it (through :meth:`on_load_checkpoint`) before loading the
        state dict; call it yourself before ``module.load_state_dict(checkpoint["state_dict"])`` when loading a
        checkpoint by hand.

        Raises:
            LeanCheckpointError: this module lacks a tensor the checkpoint left out, or its frozen tensors'
                fingerprint differs from the checkpoint's (another backbone, config, weights or random seed).
        """
        lean = checkpoint.get(LEAN_KEY)
        if not lean:
            return
        omitted = [str(k) for k in lean.get("omitted", [])]
        saved_from = lean.get("backbone")
        here = self.hparams.get("backbone")
        own = self.state_dict()
        absent = [k for k in omitted if k not in own]
        if absent:
            raise LeanCheckpointError(
                f"lean checkpoint: it was saved from backbone {saved_from!r} and leaves out {len(omitted)} frozen "
                f"tensors that this module (backbone {here!r}) lacks, e.g. {absent[:3]}; build the module from the "
                "same base (backbone name/path and config) as the run that saved it"
            )
        got = self.frozen_base_fingerprint(omitted)
        if got != lean.get("fingerprint"):
            raise LeanCheckpointError(
                f"lean checkpoint: the frozen base of this module (backbone {here!r}) differs from the one the "
                f"checkpoint was saved with (backbone {saved_from!r}): SHA-256 over the {len(omitted)} frozen "
                f"tensors is {got[:16]}..., the checkpoint's is {str(lean.get('fingerprint'))[:16]}.... Build the "
                "module from the same base (backbone name/path, config and seed of a random init), or save full "
                "checkpoints with lean_checkpoint=False"
            )
        checkpoint.setdefault("state_dict", {}).update({k: own[k] for k in omitted})

    @override
    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.restore_frozen_base(checkpoint)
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
