"""Tiny random configs of the real architectures, for offline tests and CPU smoke runs.

:func:`tiny_qwen3_5_config` is the architecture class of Qwen3.5-0.8B (hybrid Gated-DeltaNet / full-attention
decoder, M-RoPE, the Qwen3.5 vision tower with patch 16, temporal patch 2 and spatial merge 2) at toy width, with
the real special-token ids and the real (padded) vocabulary size, so the real tokenizer drives it unchanged. The
embedding alone is 248,320 x 128 = 31.8M parameters; the rest of the model is ~0.5M.
"""

from __future__ import annotations

from typing import Any

QWEN3_5_CONFIG_VOCAB_SIZE = 248_320
"""Rows of Qwen3.5's embedding (the tokenizer's 248,077 tokens padded to a multiple of 256)."""

QWEN3_5_TOKEN_IDS: dict[str, int] = {
    "image_token_id": 248056,
    "video_token_id": 248057,
    "vision_start_token_id": 248053,
    "vision_end_token_id": 248054,
}
"""Special-token ids of Qwen3.5's tokenizer, as ``Qwen3_5Config`` fields."""


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


def _tiny_text(**overrides: Any) -> dict[str, Any]:
    text = {
        "vocab_size": QWEN3_5_CONFIG_VOCAB_SIZE,
        "hidden_size": 128,
        "intermediate_size": 256,
        "num_hidden_layers": 2,
        "layer_types": ["linear_attention", "full_attention"],
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 32,
        "linear_num_key_heads": 4,
        "linear_num_value_heads": 4,
        "linear_key_head_dim": 32,
        "linear_value_head_dim": 32,
        "linear_conv_kernel_dim": 4,
        "max_position_embeddings": 4096,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": 10_000_000.0,
            "partial_rotary_factor": 0.25,
            "mrope_section": [2, 1, 1],
            "mrope_interleaved": True,
        },
        "tie_word_embeddings": False,
    }
    return _merge(text, overrides)


def _tiny_vision(**overrides: Any) -> dict[str, Any]:
    vision = {
        "depth": 2,
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_heads": 4,
        "out_hidden_size": 128,
        "patch_size": 16,
        "temporal_patch_size": 2,
        "spatial_merge_size": 2,
        "num_position_embeddings": 2304,
    }
    return _merge(vision, overrides)


def tiny_qwen3_5_config(**overrides: Any) -> Any:
    """A tiny random ``transformers.Qwen3_5Config`` of Qwen3.5-0.8B's architecture class.

    Text: hidden 128, 2 layers (one ``linear_attention`` = Gated DeltaNet, one ``full_attention``), 4 heads,
    2 KV heads, head_dim 32, intermediate 256, M-RoPE (``mrope_section [2, 1, 1]``, interleaved, partial rotary
    0.25), vocab 248,320. Vision: depth 2, hidden 64, out_hidden 128, patch 16, temporal patch 2, merge 2.
    Special-token ids are Qwen3.5's (image_pad 248056, vision_start 248053, vision_end 248054).

    Args:
        **overrides: top-level ``Qwen3_5Config`` fields; ``text_config=`` / ``vision_config=`` dicts are merged
            into the tiny sub-configs (so ``text_config={"num_hidden_layers": 4, "layer_types": [...]}`` works).

    Returns:
        The config (instantiating ``Qwen3_5Model(config)`` takes ~0.5 s on one core).

    Example:
        >>> cfg = tiny_qwen3_5_config()
        >>> cfg.text_config.hidden_size, cfg.text_config.layer_types, cfg.image_token_id
        (128, ['linear_attention', 'full_attention'], 248056)
    """
    from transformers import Qwen3_5Config

    text = _tiny_text(**overrides.pop("text_config", {}))
    vision = _tiny_vision(**overrides.pop("vision_config", {}))
    fields = {**QWEN3_5_TOKEN_IDS, "tie_word_embeddings": False, **overrides}
    return Qwen3_5Config(text_config=text, vision_config=vision, **fields)


def tiny_qwen3_vl_config(**overrides: Any) -> Any:
    """A tiny random ``transformers.Qwen3VLConfig`` (dense Qwen3 decoder + DeepStack vision tower).

    The sizes follow :func:`tiny_qwen3_5_config`; the decoder has two full-attention layers and the vision tower
    feeds DeepStack features from its first block into the first decoder layers. For offline tests the special-token
    ids and vocabulary are Qwen3.5's (same token strings, other ids than the real Qwen3-VL's 151,655 etc.), so the
    offline Qwen3.5 tokenizer drives it; a real Qwen3-VL checkpoint brings its own tokenizer and ids.

    Args:
        **overrides: as in :func:`tiny_qwen3_5_config`.

    Returns:
        The config.
    """
    from transformers import Qwen3VLConfig

    text_over = overrides.pop("text_config", {})
    text = {
        "vocab_size": QWEN3_5_CONFIG_VOCAB_SIZE,
        "hidden_size": 128,
        "intermediate_size": 256,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 32,
        "max_position_embeddings": 4096,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": 5_000_000.0,
            "mrope_section": [8, 4, 4],
            "mrope_interleaved": True,
        },
        "tie_word_embeddings": False,
    }
    text = _merge(text, text_over)
    vision = _tiny_vision(**{"deepstack_visual_indexes": [0], **overrides.pop("vision_config", {})})
    fields = {**QWEN3_5_TOKEN_IDS, "tie_word_embeddings": False, **overrides}
    return Qwen3VLConfig(text_config=text, vision_config=vision, **fields)


def build_tiny_backbone(
    num_queries: int = 8,
    image_size: int = 256,
    *,
    family: str = "qwen3_5",
    tokenizer: Any = None,
    seed: int | None = 0,
    **backbone_kwargs: Any,
) -> Any:
    """A :class:`~lightning_vrob.backbones.hf_vlm.HFVLMBackbone` on a tiny random model and the real tokenizer.

    Args:
        num_queries: learnable query tokens read out as the backbone's output.
        image_size: side the views are resized to (a multiple of 32).
        family: ``"qwen3_5"`` (default) or ``"qwen3_vl"``.
        tokenizer: a tokenizer; default the offline Qwen3.5 one (:func:`load_qwen_tokenizer`).
        seed: seed for the random weights (None: do not reseed torch's global RNG).
        **backbone_kwargs: further :class:`HFVLMBackbone` arguments (``padding_side``, ...).

    Returns:
        The backbone (hidden size 128), in training mode.

    Raises:
        ValueError: unknown ``family``.

    Example:
        >>> import torch
        >>> bb = build_tiny_backbone(num_queries=4, image_size=64)  # doctest: +SKIP
        >>> views = {"third": torch.rand(2, 3, 64, 64), "wrist": torch.rand(2, 3, 64, 64)}  # doctest: +SKIP
        >>> bb(views, ["pick up the bowl", "open the drawer"]).shape  # doctest: +SKIP
        torch.Size([2, 4, 128])
    """
    import torch

    from .hf_vlm import HFVLMBackbone
    from .tokenizer import load_qwen_tokenizer

    configs = {"qwen3_5": tiny_qwen3_5_config, "qwen3_vl": tiny_qwen3_vl_config}
    if family not in configs:
        raise ValueError(f"family: expected one of {sorted(configs)}, got {family!r}")
    config = configs[family]()
    if tokenizer is None:
        tokenizer = load_qwen_tokenizer()
    if seed is None:
        return HFVLMBackbone.from_config(
            config, tokenizer, image_size=image_size, num_queries=num_queries, **backbone_kwargs
        )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return HFVLMBackbone.from_config(
            config, tokenizer, image_size=image_size, num_queries=num_queries, **backbone_kwargs
        )


__all__ = [
    "QWEN3_5_CONFIG_VOCAB_SIZE",
    "QWEN3_5_TOKEN_IDS",
    "build_tiny_backbone",
    "tiny_qwen3_5_config",
    "tiny_qwen3_vl_config",
]
