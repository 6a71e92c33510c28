"""LoRA on a VLM backbone with the paper's module names (peft), anchored so bare ``proj`` misses the patch embedding.

The paper (App. A) applies LoRA to ``q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj, qkv, proj,
linear_fc1, linear_fc2``. Matched as plain suffixes, ``proj`` also hits Qwen's vision ``patch_embed.proj`` (a
Conv3d): a conv LoRA there adds little capacity but makes the input gradient (the adversarial attack) several times
dearer. :func:`lora_target_regex` builds a full-match pattern that excludes it. None of the paper's names matches
Qwen3.5's Gated-DeltaNet projections; ``include_linear_attn=True`` adds ``linear_attn.in_proj_qkv``, ``in_proj_z``
and ``out_proj``.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from dataclasses import dataclass

from torch import nn

PAPER_TARGETS: tuple[str, ...] = (
    "q_proj",
    "k_proj",
    "v_proj",
    "o_proj",
    "gate_proj",
    "up_proj",
    "down_proj",
    "qkv",
    "proj",
    "linear_fc1",
    "linear_fc2",
)
"""The paper's LoRA target module names (App. A, StarVLA's ``qwen_vl_interface``)."""

LINEAR_ATTN_TARGETS: tuple[str, ...] = ("linear_attn.in_proj_qkv", "linear_attn.in_proj_z", "linear_attn.out_proj")
"""Qwen3.5 Gated-DeltaNet projections (the small ``in_proj_a``/``in_proj_b`` gates are left out)."""

EXCLUDED_PARENTS: tuple[str, ...] = ("patch_embed",)
"""Module names under which no LoRA is placed (the vision Conv3d patch embedding)."""


def lora_target_regex(target_names: Sequence[str], exclude_parents: Sequence[str] = EXCLUDED_PARENTS) -> str:
    """A peft ``target_modules`` pattern (peft full-matches it) for modules whose name ends in a target.

    A target matches whole dotted components (``proj`` matches ``attn.proj``, not ``o_proj``, and
    ``linear_attn.out_proj`` matches ``layers.0.linear_attn.out_proj``); any name with a component in
    ``exclude_parents`` (``visual.patch_embed.proj``) is excluded.

    Args:
        target_names: module-name suffixes of one or more dotted components.
        exclude_parents: component names whose children are never targeted.

    Returns:
        The regular expression.

    Example:
        >>> import re
        >>> rx = lora_target_regex(["proj", "qkv"])
        >>> [bool(re.fullmatch(rx, n)) for n in ["visual.blocks.0.attn.proj", "visual.patch_embed.proj", "o_proj"]]
        [True, False, False]
    """
    alternatives = "|".join(re.escape(n) for n in target_names)
    if not exclude_parents:
        return rf"^(?:.*\.)?(?:{alternatives})$"
    excluded = "|".join(re.escape(n) for n in exclude_parents)
    return rf"^(?!(?:.*\.)?(?:{excluded})\.)(?:.*\.)?(?:{alternatives})$"


def count_trainable(module: nn.Module) -> int:
    """Number of trainable parameters (``requires_grad``) of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def apply_lora(
    backbone: nn.Module,
    *,
    r: int = 32,
    alpha: int = 64,
    dropout: float = 0.05,
    target_names: Sequence[str] = PAPER_TARGETS,
    include_linear_attn: bool = False,
) -> list[str]:
    """Inject LoRA adapters (peft) into the backbone's VLM in place and freeze its base weights.

    For an :class:`~lightning_vrob.backbones.hf_vlm.HFVLMBackbone` the adapters go into ``backbone.model``; what
    the backbone adds around it (the learnable ``queries``) keeps its ``requires_grad``. Any other module gets the
    adapters directly and all its non-LoRA parameters frozen.

    Args:
        backbone: the backbone (or a bare ``nn.Module``).
        r: LoRA rank (paper: 32).
        alpha: LoRA alpha (paper: 64; scale ``alpha / r``).
        dropout: dropout on the LoRA input (paper: 0.05).
        target_names: module-name suffixes to adapt (default the paper's 11), matched on whole dotted components,
            never under ``patch_embed``.
        include_linear_attn: also adapt Qwen3.5's Gated-DeltaNet ``in_proj_qkv``, ``in_proj_z``, ``out_proj``.

    Returns:
        The adapted module names, as in ``backbone.named_modules()`` before the call (e.g.
        ``"model.language_model.layers.1.self_attn.q_proj"``), sorted.

    Raises:
        ValueError: ``r``/``alpha``/``dropout`` out of range, empty ``target_names``, no module matched, a matched
            module is not an ``nn.Linear``, or the backbone already has LoRA layers.

    Example:
        >>> from lightning_vrob.backbones import apply_lora, build_tiny_backbone
        >>> bb = build_tiny_backbone()  # doctest: +SKIP
        >>> names = apply_lora(bb)  # doctest: +SKIP
        >>> len(names), sum(p.numel() for p in bb.parameters() if p.requires_grad)  # doctest: +SKIP
        (20, 185344)
    """
    from peft import LoraConfig, inject_adapter_in_model

    if not isinstance(r, int) or r < 1:
        raise ValueError(f"r: expected an int >= 1, got {r!r}")
    if not alpha > 0:
        raise ValueError(f"alpha: expected > 0, got {alpha!r}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout: expected a value in [0, 1), got {dropout!r}")
    if isinstance(target_names, str) or not target_names or not all(isinstance(n, str) and n for n in target_names):
        raise ValueError(f"target_names: expected a non-empty sequence of module names, got {target_names!r}")
    names = tuple(target_names) + (LINEAR_ATTN_TARGETS if include_linear_attn else ())

    inner = backbone.model if isinstance(getattr(backbone, "model", None), nn.Module) else backbone
    prefix = "model." if inner is not backbone else ""
    if any("lora_" in n for n, _ in inner.named_parameters()):
        raise ValueError("backbone: already has LoRA layers; apply_lora once per backbone")

    pattern = lora_target_regex(names)
    matched = [(n, m) for n, m in inner.named_modules() if n and re.fullmatch(pattern, n)]
    if not matched:
        raise ValueError(f"target_names: {list(names)} matched no module of {type(inner).__name__}")
    not_linear = [f"{n} ({type(m).__name__})" for n, m in matched if not isinstance(m, nn.Linear)]
    if not_linear:
        raise ValueError(f"target_names: matched modules that are not nn.Linear: {not_linear}; narrow target_names")

    config = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=pattern, bias="none")
    inject_adapter_in_model(config, inner)
    for name, param in inner.named_parameters():
        param.requires_grad_("lora_" in name)
    return sorted(prefix + n for n, _ in matched)


@dataclass(frozen=True)
class LoraSpec:
    """The LoRA to put on a transformers backbone: the options of :func:`apply_lora` as one value (paper defaults).

    :class:`~lightning_vrob.module.MultiViewVLAModule` keeps them as flat hyper-parameters (``lora_r``,
    ``lora_alpha``, ... so that LightningCLI and the YAML presets say ``model.lora_r``), builds one spec from them
    and hands it to :func:`~lightning_vrob.module.build_backbone`. The fields are named after the arguments of
    :func:`apply_lora`, which checks them when the spec is applied.

    Example:
        >>> spec = LoraSpec(r=8, alpha=16)
        >>> spec.target_names == PAPER_TARGETS, spec.include_linear_attn
        (True, False)
    """

    r: int = 32
    alpha: int = 64
    dropout: float = 0.05
    target_names: tuple[str, ...] = PAPER_TARGETS
    include_linear_attn: bool = False

    def apply(self, backbone: nn.Module) -> list[str]:
        """:func:`apply_lora` with this spec; returns the adapted module names."""
        return apply_lora(backbone, **dataclasses.asdict(self))


__all__ = [
    "EXCLUDED_PARENTS",
    "LINEAR_ATTN_TARGETS",
    "PAPER_TARGETS",
    "LoraSpec",
    "apply_lora",
    "count_trainable",
    "lora_target_regex",
]
