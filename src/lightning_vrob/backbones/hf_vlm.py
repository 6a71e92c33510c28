"""Hugging Face VLM backbones with torch-side preprocessing, so gradients reach the raw [0, 1] pixels.

:class:`HFVLMBackbone` wraps the multimodal base model of Qwen3.5 (``transformers.Qwen3_5Model``) or Qwen3-VL
(``transformers.Qwen3VLModel``), without the LM head, and maps ``(views, instruction)`` to ``num_queries`` hidden
states that an action head reads:

1. each view ``(B, 3, H, W)`` in [0, 1] is resized in torch with PIL's bicubic coefficients (antialiased when
   shrinking, clipped to [0, 1] like the PIL uint8 path) to ``image_size`` (the paper: 224 raw -> 256),
   normalised with the checkpoint's mean/std (0.5/0.5 for Qwen3.5) and patchified into exactly the HF image
   processor's ``pixel_values`` layout ``(num_images * grid_h * grid_w, 3 * temporal_patch * patch * patch)``
   (the frame duplicated over the temporal patch, patches in spatial-merge order) with ``image_grid_thw`` rows
   ``(1, grid_h, grid_w)``;
2. the chat-free prompt per sample is ``<|vision_start|><|image_pad|>*n<|vision_end|>`` for the third-person view,
   the same for the wrist view, the instruction's tokens, then ``num_queries`` placeholder positions whose input
   embeddings are replaced by a learnable ``nn.Parameter`` (no textual action tokens, which Qwen3.5's BPE splits);
3. image features are scattered into the image-pad positions, 3D M-RoPE positions come from the model's own
   ``get_rope_index`` (with ``mm_token_type_ids``), the decoder runs on ``inputs_embeds`` and the last hidden
   states at the query positions are returned.

Batches of instructions of different lengths are padded (right padding by default: exact for the causal decoder
and the Gated-DeltaNet layers; left padding is supported too).

The vision patch embedding is a ``Conv3d`` with stride = kernel; :class:`LinearPatchEmbed` computes it as one
``F.linear`` with the flattened kernel (same result, same parameter names), whose input gradient is far cheaper on
CPU than the Conv3d's (the attack's cost); :meth:`HFVLMBackbone.forward` also skips the processor's duplicated
temporal frame (kernel summed over time instead), which halves that matrix multiply.
"""

from __future__ import annotations

import functools
import logging
import os
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..batch import VIEW_NAMES, validate_instruction, validate_views

log = logging.getLogger(__name__)

SUPPORTED_FAMILIES: tuple[str, ...] = ("qwen3_5", "qwen3_vl")
"""``config.model_type`` values :class:`HFVLMBackbone` runs."""

_MODEL_CLASSES: dict[str, tuple[str, str]] = {
    # family: (base multimodal model, checkpoint class with the LM head)
    "qwen3_5": ("Qwen3_5Model", "Qwen3_5ForConditionalGeneration"),
    "qwen3_vl": ("Qwen3VLModel", "Qwen3VLForConditionalGeneration"),
}

_NOT_IMPLEMENTED: dict[str, str] = {
    "paligemma": (
        "PaliGemma (model_type 'paligemma') is not supported by HFVLMBackbone yet: it needs SigLIP preprocessing at "
        "224 px (pixel_values (N, 3, 224, 224)), 256 '<image>' tokens per view, a BOS/newline prompt layout and "
        "prefix-LM attention over image + prompt tokens, none of which this Qwen-layout backbone implements. "
        "Use a Qwen3.5 or Qwen3-VL checkpoint."
    ),
}

_DEFAULT_NORM: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "qwen3_5": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
    "qwen3_vl": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}
"""Image mean/std of each family's released preprocessor configs (used when a checkpoint has none)."""


def detect_family(model_type: str) -> str:
    """Map a ``config.model_type`` onto a supported family.

    Raises:
        NotImplementedError: a known family this backbone does not implement (PaliGemma), with the reason.
        ValueError: any other model type, naming it and the supported ones.
    """
    if model_type in _MODEL_CLASSES:
        return model_type
    if model_type in _NOT_IMPLEMENTED:
        raise NotImplementedError(_NOT_IMPLEMENTED[model_type])
    raise ValueError(
        f"config.model_type: expected one of {list(SUPPORTED_FAMILIES)} (or 'paligemma', not implemented), "
        f"got {model_type!r}"
    )


@dataclass(frozen=True)
class ImageSpec:
    """What the torch preprocessing needs to reproduce the HF image processor.

    Attributes:
        image_size: square side the views are resized to.
        patch_size: spatial patch side of the vision tower.
        temporal_patch_size: frames per temporal patch (an image is duplicated to fill it).
        merge_size: spatial merge factor (``merge_size**2`` patches become one LLM token).
        mean: per-channel normalisation mean (on [0, 1] pixels).
        std: per-channel normalisation std.
    """

    image_size: int
    patch_size: int
    temporal_patch_size: int
    merge_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @property
    def grid(self) -> int:
        """Patches per side."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        """Rows of ``pixel_values`` per image."""
        return self.grid * self.grid

    @property
    def num_tokens(self) -> int:
        """LLM tokens (``<|image_pad|>`` positions) per image."""
        return self.num_patches // (self.merge_size * self.merge_size)


@functools.lru_cache(maxsize=64)
def _pil_bicubic_weights(in_size: int, out_size: int) -> Tensor:
    """PIL's bicubic resampling matrix ``(out_size, in_size)`` (float64, CPU), antialiased when shrinking.

    Follows Pillow's ``precompute_coeffs``: output pixel centre ``(i + 0.5) * scale``, Keys cubic with a = -0.5,
    support ``2 * max(scale, 1)``, taps clipped to the image and renormalised.
    """
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = 2.0 * filterscale
    weights = torch.zeros(out_size, in_size, dtype=torch.float64)
    for i in range(out_size):
        center = (i + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), in_size)
        t = ((torch.arange(lo, hi, dtype=torch.float64) - center + 0.5) / filterscale).abs()
        a = -0.5
        w = torch.where(
            t < 1.0,
            ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0,
            torch.where(t < 2.0, (((t - 5.0) * t + 8.0) * t - 4.0) * a, torch.zeros_like(t)),
        )
        weights[i, lo:hi] = w / w.sum()
    return weights


_WEIGHT_CACHE: dict[tuple[int, int, str, torch.dtype], Tensor] = {}


def _resize_weights(in_size: int, out_size: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    key = (in_size, out_size, str(device), dtype)
    w = _WEIGHT_CACHE.get(key)
    if w is None:
        w = _WEIGHT_CACHE[key] = _pil_bicubic_weights(in_size, out_size).to(device=device, dtype=dtype)
    return w


def pil_bicubic_resize(x: Tensor, size: int | tuple[int, int]) -> Tensor:
    """Resize ``(N, C, H, W)`` [0, 1] images like PIL's ``Image.resize(..., BICUBIC)``, differentiably.

    Two matrix multiplies with Pillow's coefficients (horizontal pass, clip to [0, 1], vertical pass, clip), so the
    result equals the PIL uint8 path of the HF image processors up to PIL's rounding to 8 bits (at most ~1/255).
    ``torch.nn.functional.interpolate(mode="bicubic", antialias=True)`` on floats differs from PIL by up to ~20
    levels on textured images, hence this. A pass whose size already matches is skipped, as PIL does.

    Args:
        x: images in [0, 1].
        size: output side, or ``(height, width)``.
    """
    out_h, out_w = (size, size) if isinstance(size, int) else size
    h, w = x.shape[-2:]
    if w != out_w:
        x = (x @ _resize_weights(w, out_w, x.device, x.dtype).T).clamp(0.0, 1.0)
    if h != out_h:
        x = (_resize_weights(h, out_h, x.device, x.dtype) @ x).clamp(0.0, 1.0)
    return x


def patchify(x: Tensor, patch_size: int, temporal_patch_size: int, merge_size: int) -> Tensor:
    """Normalised ``(N, C, H, W)`` images -> ``pixel_values`` ``(N * gh * gw, C * T * P * P)`` in HF's layout.

    Rows run over images, then merge blocks (row-major), then the ``merge x merge`` patches inside a block; each row
    is (channel, temporal copy, patch row, patch column), the image repeated ``temporal_patch_size`` times.
    """
    n, c, h, w = x.shape
    gh, gw = h // patch_size, w // patch_size
    m = merge_size
    x = x.reshape(n, c, gh // m, m, patch_size, gw // m, m, patch_size)
    x = x.permute(0, 2, 5, 3, 6, 1, 4, 7)  # (n, bh, bw, mh, mw, c, ph, pw)
    x = x.unsqueeze(6).expand(*x.shape[:6], temporal_patch_size, patch_size, patch_size)
    return x.reshape(n * gh * gw, c * temporal_patch_size * patch_size * patch_size)


class LinearPatchEmbed(nn.Module):
    """Qwen's ``Conv3d`` patch embedding computed as one matrix multiply (mathematically identical).

    The Conv3d has stride = kernel over exactly one ``(C, T, P, P)`` patch per row of ``pixel_values``, so it is
    ``F.linear(rows, weight.flatten(1), bias)``. It also accepts *temporally folded* rows ``(rows, C*P*P)`` of a
    still image (the processor's T identical copies left out): the conv of T equal frames is the conv of one frame
    with the kernel summed over T, which halves the largest matrix multiply of the vision tower and its input
    gradient. The original ``proj`` module is kept (same state-dict keys, so checkpoints load either way); if
    something wraps it (a LoRA on the conv), the wrapped module is called instead.

    Args:
        patch_embed: the model's ``visual.patch_embed`` (``Qwen3_5VisionPatchEmbed`` / ``Qwen3VLVisionPatchEmbed``).

    Raises:
        TypeError: ``patch_embed.proj`` is not a Conv3d with stride equal to its kernel.
    """

    def __init__(self, patch_embed: nn.Module) -> None:
        super().__init__()
        proj = patch_embed.proj
        if not isinstance(proj, nn.Conv3d) or tuple(proj.stride) != tuple(proj.kernel_size) or proj.groups != 1:
            raise TypeError(f"patch_embed.proj: expected a Conv3d with stride == kernel_size, got {proj!r}")
        self.proj = proj
        self.in_channels = proj.in_channels
        self.embed_dim = proj.out_channels
        self.temporal_patch_size, self.patch_size = int(proj.kernel_size[0]), int(proj.kernel_size[1])

    @property
    def folded_width(self) -> int:
        """Row width of temporally folded input, ``C * P * P``."""
        return self.in_channels * self.patch_size * self.patch_size

    def forward(self, hidden_states: Tensor) -> Tensor:
        """``(rows, C*T*P*P)`` or folded ``(rows, C*P*P)`` pixel rows -> ``(rows, embed_dim)`` patch embeddings."""
        c, t, p = self.in_channels, self.temporal_patch_size, self.patch_size
        width = hidden_states.shape[-1]
        if width not in (c * t * p * p, c * p * p):
            raise ValueError(
                f"pixel_values: expected rows of {c * t * p * p} (or folded {c * p * p}) values, got {width}"
            )
        folded = width == c * p * p and t > 1
        proj = self.proj
        if isinstance(proj, nn.Conv3d):
            weight = proj.weight
            kernel = weight.sum(dim=2) if folded else weight
            return F.linear(hidden_states.to(weight.dtype), kernel.reshape(weight.shape[0], -1), proj.bias)
        dtype = next(proj.parameters()).dtype
        if folded:
            cube = hidden_states.view(-1, c, 1, p, p).expand(-1, c, t, p, p)
        else:
            cube = hidden_states.view(-1, c, t, p, p)
        return proj(cube.to(dtype)).view(-1, self.embed_dim)


def use_linear_patch_embed(model: nn.Module) -> None:
    """Replace ``model.visual.patch_embed`` by :class:`LinearPatchEmbed` (in place; no-op if already done)."""
    visual = model.visual
    if not isinstance(visual.patch_embed, LinearPatchEmbed):
        visual.patch_embed = LinearPatchEmbed(visual.patch_embed)


class _LRU:
    """A small least-recently-used cache (picklable, unlike ``functools.lru_cache`` on a bound method)."""

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._data: OrderedDict[str, tuple[int, ...]] = OrderedDict()

    def get(self, key: str) -> tuple[int, ...] | None:
        value = self._data.get(key)
        if value is not None:
            self._data.move_to_end(key)
        return value

    def put(self, key: str, value: tuple[int, ...]) -> None:
        self._data[key] = value
        self._data.move_to_end(key)
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)

    def __len__(self) -> int:
        return len(self._data)


def _read_image_norm(name_or_path: str, family: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Image mean/std from the checkpoint's ``preprocessor_config.json``, else the family default."""
    from transformers.image_processing_base import ImageProcessingMixin

    try:
        cfg, _ = ImageProcessingMixin.get_image_processor_dict(name_or_path)
    except (OSError, ValueError) as err:
        log.info("no preprocessor config for %s (%s); using %s defaults", name_or_path, err, family)
        return _DEFAULT_NORM[family]
    mean, std = cfg.get("image_mean"), cfg.get("image_std")
    if mean is None or std is None:
        return _DEFAULT_NORM[family]
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


class HFVLMBackbone(nn.Module):
    """A Qwen3.5 / Qwen3-VL multimodal base model as a multi-view backbone: ``(views, instruction) -> queries``.

    Args:
        model: the multimodal base model (``transformers.Qwen3_5Model`` or ``transformers.Qwen3VLModel``),
            not the ``...ForConditionalGeneration`` wrapper.
        tokenizer: its tokenizer (``<|vision_start|>``, ``<|image_pad|>``, ``<|vision_end|>`` ids must match
            the model config).
        image_size: square side each view is resized to; a multiple of ``patch_size * merge_size`` (32).
        num_queries: number of learnable query embeddings appended after the instruction; their last hidden
            states are the output.
        image_mean: normalisation mean (default: the family's, 0.5 for Qwen3.5).
        image_std: normalisation std (default: the family's, 0.5 for Qwen3.5).
        padding_side: ``"right"`` (default) or ``"left"`` padding of a batch of instructions.
        linear_patch_embed: compute the Conv3d patch embedding as one ``F.linear`` (identical output, much
            cheaper input gradient on CPU).
        instruction_cache_size: tokenised instructions kept in the LRU cache.

    Attributes:
        hidden_size: width of the returned hidden states.
        family: ``"qwen3_5"`` or ``"qwen3_vl"``.
        queries: the learnable ``(num_queries, hidden_size)`` query embeddings.
        image_spec: the preprocessing parameters (:class:`ImageSpec`).

    Raises:
        ValueError: an argument is out of range, the model family is unknown, or the tokenizer's special-token ids
            disagree with the model config.
        NotImplementedError: a PaliGemma model.

    Example:
        >>> import torch
        >>> from lightning_vrob.backbones import build_tiny_backbone
        >>> bb = build_tiny_backbone(num_queries=8, image_size=64)  # doctest: +SKIP
        >>> views = {"third": torch.rand(2, 3, 224, 224), "wrist": torch.rand(2, 3, 224, 224)}  # doctest: +SKIP
        >>> bb(views, ["put the bowl on the plate", "open the top drawer"]).shape  # doctest: +SKIP
        torch.Size([2, 8, 128])
    """

    def __init__(
        self,
        model: nn.Module,
        tokenizer: Any,
        *,
        image_size: int = 256,
        num_queries: int = 8,
        image_mean: Sequence[float] | None = None,
        image_std: Sequence[float] | None = None,
        padding_side: Literal["left", "right"] = "right",
        linear_patch_embed: bool = True,
        instruction_cache_size: int = 4096,
    ) -> None:
        super().__init__()
        config = getattr(model, "config", None)
        if config is None or not hasattr(config, "vision_config") or not hasattr(model, "visual"):
            raise ValueError(
                f"model: expected a multimodal base model such as transformers.Qwen3_5Model, got {type(model).__name__}"
            )
        self.family = detect_family(config.model_type)
        if not isinstance(num_queries, int) or num_queries < 1:
            raise ValueError(f"num_queries: expected an int >= 1, got {num_queries!r}")
        if padding_side not in ("left", "right"):
            raise ValueError(f"padding_side: expected 'left' or 'right', got {padding_side!r}")
        if not isinstance(instruction_cache_size, int) or instruction_cache_size < 0:
            raise ValueError(f"instruction_cache_size: expected an int >= 0, got {instruction_cache_size!r}")
        vcfg = config.vision_config
        patch, merge, temporal = int(vcfg.patch_size), int(vcfg.spatial_merge_size), int(vcfg.temporal_patch_size)
        factor = patch * merge
        if not isinstance(image_size, int) or image_size < factor or image_size % factor:
            raise ValueError(
                f"image_size: expected a positive multiple of patch_size * merge_size = {factor}, got {image_size!r}"
            )
        default_mean, default_std = _DEFAULT_NORM[self.family]
        mean = tuple(float(v) for v in (image_mean if image_mean is not None else default_mean))
        std = tuple(float(v) for v in (image_std if image_std is not None else default_std))
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError(f"image_mean/image_std: expected 3 values each (std > 0), got {mean} / {std}")
        self.image_spec = ImageSpec(image_size, patch, temporal, merge, mean, std)  # type: ignore[arg-type]

        self.model = model
        self.tokenizer = tokenizer
        self.padding_side = padding_side
        self.num_queries = num_queries
        self.hidden_size = int(config.text_config.hidden_size)
        self._check_tokenizer(tokenizer, config)
        if linear_patch_embed:
            use_linear_patch_embed(model)

        emb = model.get_input_embeddings().weight
        # 0.02 (transformers' initializer_range) where the embedding has no values: empty or on the meta device
        std0 = float(emb.detach().float().std()) if emb.numel() and not emb.is_meta else 0.02
        self.queries = nn.Parameter(torch.randn(num_queries, self.hidden_size, dtype=emb.dtype) * std0)

        self.register_buffer("_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        n_img = self.image_spec.num_tokens
        group = [self._vision_start_id, *([self._image_id] * n_img), self._vision_end_id]
        self._prefix: tuple[int, ...] = tuple(group * len(VIEW_NAMES))
        self._cache = _LRU(instruction_cache_size)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str | os.PathLike[str],
        *,
        image_size: int = 256,
        num_queries: int = 8,
        dtype: torch.dtype | str | None = None,
        tokenizer: Any = None,
        **kwargs: Any,
    ) -> HFVLMBackbone:
        """Load a released checkpoint (local folder or hub id) without its LM head; ``trust_remote_code=False``.

        Args:
            name_or_path: e.g. ``"Qwen/Qwen3.5-0.8B"`` or a folder with ``config.json`` and weights.
            image_size: see the class.
            num_queries: see the class.
            dtype: weight dtype (default ``torch.float32``, right for Lightning's ``bf16-mixed``; ``"auto"`` keeps
                the checkpoint's).
            tokenizer: a tokenizer; default ``AutoTokenizer.from_pretrained(name_or_path)``.
            **kwargs: further class arguments (``padding_side``, ``image_mean``, ...); the image mean/std default
                to the checkpoint's ``preprocessor_config.json``.

        Raises:
            ValueError: the checkpoint's ``model_type`` is not a supported family.
            NotImplementedError: a PaliGemma checkpoint.
        """
        import transformers

        from .tokenizer import load_qwen_tokenizer

        path = os.fspath(name_or_path)
        config = transformers.AutoConfig.from_pretrained(path, trust_remote_code=False)
        family = detect_family(config.model_type)
        full_cls = getattr(transformers, _MODEL_CLASSES[family][1])
        full = full_cls.from_pretrained(
            path, config=config, dtype=torch.float32 if dtype is None else dtype, trust_remote_code=False
        )
        model = full.model
        del full  # drop the LM head
        if "image_mean" not in kwargs or "image_std" not in kwargs:
            mean, std = _read_image_norm(path, family)
            kwargs.setdefault("image_mean", mean)
            kwargs.setdefault("image_std", std)
        tok = tokenizer if tokenizer is not None else load_qwen_tokenizer(path)
        return cls(model, tok, image_size=image_size, num_queries=num_queries, **kwargs)

    @classmethod
    def from_config(
        cls,
        config: Any,
        tokenizer: Any,
        *,
        image_size: int = 256,
        num_queries: int = 8,
        dtype: torch.dtype | None = None,
        **kwargs: Any,
    ) -> HFVLMBackbone:
        """A randomly initialised backbone from a config (e.g. :func:`~lightning_vrob.backbones.tiny_qwen3_5_config`).

        Args:
            config: a ``Qwen3_5Config`` or ``Qwen3VLConfig``.
            tokenizer: a tokenizer whose special-token ids match ``config``.
            image_size: see the class.
            num_queries: see the class.
            dtype: weight dtype (default float32).
            **kwargs: further class arguments.

        Raises:
            ValueError: unknown ``config.model_type``.
            NotImplementedError: a PaliGemma config.
        """
        import transformers

        family = detect_family(getattr(config, "model_type", type(config).__name__))
        model = getattr(transformers, _MODEL_CLASSES[family][0])(config)
        if dtype is not None:
            model = model.to(dtype)
        return cls(model, tokenizer, image_size=image_size, num_queries=num_queries, **kwargs)

    # ------------------------------------------------------------------ checks
    def _check_tokenizer(self, tok: Any, config: Any) -> None:
        names = {
            "<|vision_start|>": ("vision_start_token_id", "_vision_start_id"),
            "<|vision_end|>": ("vision_end_token_id", "_vision_end_id"),
            "<|image_pad|>": ("image_token_id", "_image_id"),
        }
        for token, (field, attr) in names.items():
            want = int(getattr(config, field))
            got = tok.convert_tokens_to_ids(token)
            if got != want:
                raise ValueError(
                    f"tokenizer: {token!r} has id {got}, but the model config's {field} is {want}; "
                    "use the checkpoint's own tokenizer"
                )
            setattr(self, attr, want)
        self._video_id = int(getattr(config, "video_token_id", -1))
        vocab = int(config.text_config.vocab_size)
        if len(tok) > vocab:
            raise ValueError(f"tokenizer: {len(tok)} tokens do not fit the model's vocab_size {vocab}")
        pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
        if pad is None:
            raise ValueError("tokenizer: needs a pad_token or eos_token (used for padding and query placeholders)")
        self._pad_id = int(pad)

    def _check_inputs(self, views: Any, instruction: Any) -> int:
        # the batch contract's checks, less the value range: that one costs a device sync per view, on every forward
        # of every attack step (the module's validate_batch checks the values of the training batches)
        b = validate_views(views, check_values=False)
        validate_instruction(instruction, b)
        return b

    # ------------------------------------------------------------------ preprocessing
    @property
    def num_image_tokens(self) -> int:
        """``<|image_pad|>`` positions per view."""
        return self.image_spec.num_tokens

    def preprocess(self, views: Mapping[str, Tensor], *, fold_temporal: bool = False) -> tuple[Tensor, Tensor]:
        """Raw views -> (``pixel_values``, ``image_grid_thw``) exactly as the HF image processor lays them out.

        Args:
            views: ``{"third": (B,3,H,W), "wrist": (B,3,H,W)}`` float in [0, 1] (H, W may differ per view).
            fold_temporal: leave out the processor's temporal copies (rows of ``3 * P * P``), which only
                :class:`LinearPatchEmbed` accepts; :meth:`forward` uses this.

        Returns:
            ``pixel_values`` ``(2B * grid**2, 3 * T * P * P)`` float32 (images ordered sample 0 third, sample 0
            wrist, sample 1 third, ...) and ``image_grid_thw`` ``(2B, 3)`` int64 rows ``(1, grid, grid)``, both on
            the views' device; differentiable w.r.t. the views.
        """
        spec = self.image_spec
        resized = [pil_bicubic_resize(views[name].float(), spec.image_size) for name in VIEW_NAMES]
        x = torch.stack(resized, dim=1).flatten(0, 1)  # (2B, 3, S, S), per-sample view order
        mean, std = self._mean.to(x.device), self._std.to(x.device)
        x = (x - mean) / std
        temporal = 1 if fold_temporal else spec.temporal_patch_size
        pixel_values = patchify(x, spec.patch_size, temporal, spec.merge_size)
        grid = torch.tensor([[1, spec.grid, spec.grid]], dtype=torch.long, device=x.device).expand(x.shape[0], 3)
        return pixel_values, grid.contiguous()

    def encode_instruction(self, text: str) -> tuple[int, ...]:
        """Token ids of one instruction (LRU-cached; no special tokens added).

        Raises:
            ValueError: the text contains a vision/image/video special token (it would break the image layout).
        """
        ids = self._cache.get(text)
        if ids is None:
            ids = tuple(self.tokenizer.encode(text, add_special_tokens=False))
            reserved = {self._image_id, self._video_id, self._vision_start_id, self._vision_end_id}
            if reserved.intersection(ids):
                raise ValueError(f"instruction: {text!r} contains a vision special token; remove it")
            if self._cache.maxsize:
                self._cache.put(text, ids)
        return ids

    def build_text_inputs(self, instruction: Sequence[str]) -> dict[str, Tensor]:
        """The padded token layout of a batch, on CPU.

        Returns:
            ``input_ids``, ``attention_mask``, ``mm_token_type_ids`` ``(B, L)`` (queries hold the pad id, image
            pads are type 1) and ``query_positions`` ``(B, num_queries)``.
        """
        q = self.num_queries
        rows = [self._prefix + self.encode_instruction(s) + (self._pad_id,) * q for s in instruction]
        b, length = len(rows), max(len(r) for r in rows)
        input_ids = torch.full((b, length), self._pad_id, dtype=torch.long)
        attention_mask = torch.zeros((b, length), dtype=torch.long)
        query_positions = torch.empty((b, q), dtype=torch.long)
        for i, row in enumerate(rows):
            n = len(row)
            start = 0 if self.padding_side == "right" else length - n
            input_ids[i, start : start + n] = torch.tensor(row, dtype=torch.long)
            attention_mask[i, start : start + n] = 1
            query_positions[i] = torch.arange(start + n - q, start + n)
        mm_token_type_ids = (input_ids == self._image_id).to(torch.int32)
        return {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "mm_token_type_ids": mm_token_type_ids,
            "query_positions": query_positions,
        }

    # ------------------------------------------------------------------ forward
    def forward(self, views: Mapping[str, Tensor], instruction: Sequence[str]) -> Tensor:
        """Encode two views and an instruction per sample into ``num_queries`` hidden states.

        Args:
            views: ``{"third": (B,3,H,W), "wrist": (B,3,H,W)}`` raw float pixels in [0, 1].
            instruction: B strings.

        Returns:
            ``(B, num_queries, hidden_size)`` last hidden states at the query positions (model dtype).

        Raises:
            BatchContractError: views or instruction do not follow the batch contract.
        """
        b = self._check_inputs(views, instruction)
        device = self.queries.device
        fold = isinstance(self.model.visual.patch_embed, LinearPatchEmbed)
        pixel_values, grid_thw = self.preprocess({k: views[k].to(device) for k in VIEW_NAMES}, fold_temporal=fold)
        text = self.build_text_inputs(instruction)
        # M-RoPE positions from the model's own routine, on CPU (it loops in Python), then moved once.
        cpu_grid = torch.tensor([[1, self.image_spec.grid, self.image_spec.grid]]).expand(grid_thw.shape[0], 3)
        position_ids, _ = self.model.get_rope_index(
            text["input_ids"],
            mm_token_type_ids=text["mm_token_type_ids"],
            image_grid_thw=cpu_grid,
            attention_mask=text["attention_mask"],
        )
        input_ids = text["input_ids"].to(device)
        attention_mask = text["attention_mask"].to(device)
        position_ids = position_ids.to(device)
        qpos = text["query_positions"].to(device)

        embeds = self.model.get_input_embeddings()(input_ids)
        image_out = self.model.get_image_features(pixel_values, grid_thw, return_dict=True)
        image_embeds = torch.cat(image_out.pooler_output, dim=0).to(embeds.dtype)
        image_mask = input_ids == self._image_id
        n_tokens = b * len(VIEW_NAMES) * self.image_spec.num_tokens  # by construction of the prompt; no device sync
        if image_embeds.shape[0] != n_tokens:
            raise RuntimeError(
                f"the vision tower returned {image_embeds.shape[0]} features for {n_tokens} image tokens"
            )
        embeds = embeds.masked_scatter(image_mask.unsqueeze(-1), image_embeds)
        rows = torch.arange(b, device=device).repeat_interleave(self.num_queries)
        cols = qpos.reshape(-1)
        queries = self.queries.to(embeds.dtype).unsqueeze(0).expand(b, -1, -1).reshape(-1, self.hidden_size)
        embeds = embeds.index_put((rows, cols), queries)

        extra: dict[str, Any] = {}
        if self.family == "qwen3_vl":
            extra["visual_pos_masks"] = image_mask
            extra["deepstack_visual_embeds"] = [
                torch.cat(f, dim=0).to(embeds.dtype) for f in image_out.deepstack_features
            ]
        out = self.model.language_model(
            inputs_embeds=embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            use_cache=False,
            **extra,
        )
        return out.last_hidden_state[rows, cols].view(b, self.num_queries, self.hidden_size)

    def extra_repr(self) -> str:
        s = self.image_spec
        return (
            f"family={self.family}, image_size={s.image_size}, image_tokens_per_view={s.num_tokens}, "
            f"num_queries={self.num_queries}, hidden_size={self.hidden_size}, padding_side={self.padding_side}"
        )


__all__ = [
    "SUPPORTED_FAMILIES",
    "HFVLMBackbone",
    "ImageSpec",
    "LinearPatchEmbed",
    "detect_family",
    "patchify",
    "pil_bicubic_resize",
    "use_linear_patch_embed",
]
