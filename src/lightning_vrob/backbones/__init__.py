"""Backbones: Hugging Face Qwen3.5 / Qwen3-VL with torch-side preprocessing, tiny configs, tokenizer, LoRA, and the
small vision backbones (``cnn``, ``mobilenet``) selectable by name through :func:`register_backbone`.

Importing this package is cheap: ``transformers`` and ``peft`` are imported when a backbone, config, tokenizer or
adapter is built. A new named backbone is one module with a ``@register_backbone("<name>")`` class and one import
line below (``docs/INTERFACES.md``).
"""

from . import cnn, mobilenet  # noqa: F401 - they register "cnn" and "mobilenet"
from .hf_vlm import SUPPORTED_FAMILIES, HFVLMBackbone, ImageSpec, LinearPatchEmbed, detect_family, pil_bicubic_resize
from .lora import LINEAR_ATTN_TARGETS, PAPER_TARGETS, apply_lora, count_trainable, lora_target_regex
from .registry import register_backbone, registered_backbones
from .tiny import build_tiny_backbone, tiny_qwen3_5_config, tiny_qwen3_vl_config
from .tokenizer import count_tokens, load_qwen_tokenizer, marker_token_counts

__all__ = [
    "LINEAR_ATTN_TARGETS",
    "PAPER_TARGETS",
    "SUPPORTED_FAMILIES",
    "HFVLMBackbone",
    "ImageSpec",
    "LinearPatchEmbed",
    "apply_lora",
    "build_tiny_backbone",
    "count_tokens",
    "count_trainable",
    "detect_family",
    "load_qwen_tokenizer",
    "lora_target_regex",
    "marker_token_counts",
    "pil_bicubic_resize",
    "register_backbone",
    "registered_backbones",
    "tiny_qwen3_5_config",
    "tiny_qwen3_vl_config",
]
