"""A small two-camera CNN + transformer-fusion backbone.

It speaks the same interface as :class:`~lightning_vrob.backbones.hf_vlm.HFVLMBackbone`
(``forward(views, instruction) -> (B, num_queries, hidden_size)``), so it can stand in for the VLM in
fast tests, in benchmarks as the "second small model", and in CPU-scale studies. Each view has its own
convolutional encoder (as in two-stream policies); the instruction is embedded with a hashed bag of
words (no tokenizer download); learnable action queries attend to both views' tokens and the text
token through a small transformer encoder. Images enter as raw [0, 1] pixels and are resized and
normalised in torch, so input gradients reach the raw pixels.
"""

from __future__ import annotations

import re
import zlib
from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lightning_vrob._checks import is_int
from lightning_vrob.backbones.registry import register_backbone
from lightning_vrob.batch import VIEW_NAMES

_WORD = re.compile(r"[a-z0-9]+")


@lru_cache(maxsize=4096)
def _hash_words(text: str, buckets: int) -> tuple[int, ...]:
    words = _WORD.findall(text.lower()) or ["<empty>"]
    return tuple(zlib.crc32(w.encode()) % buckets for w in words)


def _conv_encoder(width: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(3, width // 4, 5, stride=2, padding=2),
        nn.GELU(),
        nn.Conv2d(width // 4, width // 2, 3, stride=2, padding=1),
        nn.GELU(),
        nn.Conv2d(width // 2, width, 3, stride=2, padding=1),
        nn.GELU(),
        nn.Conv2d(width, width, 3, stride=2, padding=1),
        nn.GELU(),
    )


@register_backbone("cnn")
class SmallCNNBackbone(nn.Module):
    """Two per-view CNN encoders fused with learnable action queries by a small transformer.

    Args:
        hidden_size: token width.
        num_queries: number of action-query outputs (the head's chunk length for OFT/flow).
        image_size: views are resized to this square size inside the module.
        grid: each view is pooled to ``grid x grid`` tokens.
        depth: transformer layers.
        heads: attention heads.
        vocab_buckets: hash buckets for instruction words.

    Example:
        >>> import torch
        >>> bb = SmallCNNBackbone(hidden_size=32, num_queries=8, image_size=64)
        >>> v = {"third": torch.rand(2, 3, 64, 64), "wrist": torch.rand(2, 3, 64, 64)}
        >>> bb(v, ["pick up the bowl", "open the drawer"]).shape
        torch.Size([2, 8, 32])
    """

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(
        self,
        hidden_size: int = 128,
        num_queries: int = 8,
        image_size: int = 128,
        grid: int = 4,
        depth: int = 2,
        heads: int = 4,
        vocab_buckets: int = 4096,
    ) -> None:
        super().__init__()
        check_fusion_sizes(hidden_size, num_queries, image_size, grid, depth, heads, vocab_buckets)
        if hidden_size % heads or hidden_size % 4:
            raise ValueError(f"hidden_size: expected a multiple of heads ({heads}) and of 4, got {hidden_size}")
        self.hidden_size, self.num_queries, self.image_size, self.grid = hidden_size, num_queries, image_size, grid
        self.vocab_buckets = vocab_buckets
        self.encoders = nn.ModuleDict({v: _conv_encoder(hidden_size) for v in VIEW_NAMES})
        init_query_fusion(self, hidden_size, num_queries, grid, depth, heads, vocab_buckets)

    def preprocess(self, x: Tensor) -> Tensor:
        """Resize (bilinear, antialiased) and normalise a raw [0,1] batch (B,3,H,W)."""
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(
                x, size=(self.image_size, self.image_size), mode="bilinear", antialias=True, align_corners=False
            )
        return (x - self._mean.to(x.dtype)) / self._std.to(x.dtype)

    def embed_text(self, instruction: list[str], device: torch.device) -> Tensor:
        ids, offsets = [], []
        for s in instruction:
            offsets.append(len(ids))
            ids.extend(_hash_words(s, self.vocab_buckets))
        return self.text(torch.tensor(ids, device=device), torch.tensor(offsets, device=device))

    def forward(self, views: dict[str, Tensor], instruction: list[str]) -> Tensor:
        tokens = []
        for i, v in enumerate(VIEW_NAMES):
            f = self.encoders[v](self.preprocess(views[v]))
            f = F.adaptive_avg_pool2d(f, self.grid).flatten(2).transpose(1, 2)
            tokens.append(f + self.pos_embed + self.view_embed[i])
        b = tokens[0].shape[0]
        text = self.embed_text(list(instruction), tokens[0].device).unsqueeze(1).to(tokens[0].dtype)
        seq = torch.cat([self.queries.expand(b, -1, -1).to(text.dtype), text, *tokens], dim=1)
        return self.norm(self.fusion(seq)[:, : self.num_queries])


def check_fusion_sizes(
    hidden_size: int, num_queries: int, image_size: int, grid: int, depth: int, heads: int, vocab_buckets: int
) -> None:
    """Check the sizes of a two-camera backbone with :func:`init_query_fusion`: each a positive int (not a bool).

    Raises:
        ValueError: naming the first size that is not, and its value.

    Example:
        >>> check_fusion_sizes(128, 8, 128, 4, 2, 4, 0)
        Traceback (most recent call last):
        ...
        ValueError: vocab_buckets: expected a positive int, got 0
    """
    sizes = {
        "hidden_size": hidden_size,
        "num_queries": num_queries,
        "image_size": image_size,
        "grid": grid,
        "depth": depth,
        "heads": heads,
        "vocab_buckets": vocab_buckets,
    }
    for name, val in sizes.items():
        if not is_int(val, 1):
            raise ValueError(f"{name}: expected a positive int, got {val!r}")


def init_query_fusion(
    module: nn.Module, hidden_size: int, num_queries: int, grid: int, depth: int, heads: int, vocab_buckets: int
) -> None:
    """Add the fusion parts shared by the two-camera backbones to ``module`` (after its view encoders).

    View and position embeddings of the ``grid x grid`` tokens per view, the hashed bag-of-words text embedding,
    the learnable action queries, the transformer fusion and the ImageNet normalisation buffers; created in a
    fixed order so that a seed gives the same initialisation in every backbone using it.
    """
    module.view_embed = nn.Parameter(torch.zeros(len(VIEW_NAMES), 1, hidden_size))
    module.pos_embed = nn.Parameter(torch.randn(1, grid * grid, hidden_size) * 0.02)
    module.text = nn.EmbeddingBag(vocab_buckets, hidden_size, mode="mean")
    module.queries = nn.Parameter(torch.randn(1, num_queries, hidden_size) * 0.02)
    layer = nn.TransformerEncoderLayer(
        hidden_size, heads, 2 * hidden_size, dropout=0.0, batch_first=True, norm_first=True, activation="gelu"
    )
    module.fusion = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
    module.norm = nn.LayerNorm(hidden_size)
    module.register_buffer("_mean", torch.tensor(SmallCNNBackbone.MEAN).view(1, 3, 1, 1), persistent=False)
    module.register_buffer("_std", torch.tensor(SmallCNNBackbone.STD).view(1, 3, 1, 1), persistent=False)
