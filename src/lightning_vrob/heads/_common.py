"""Building blocks shared by the action heads."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lightning_vrob._checks import is_int


class ResidualMLPBlock(nn.Module):
    """Pre-norm residual MLP block (LayerNorm -> Linear -> GELU -> Linear, added to the input)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fc2(torch.nn.functional.gelu(self.fc1(self.norm(x))))


def check_positive(name: str, value: int) -> int:
    if not is_int(value, 1):
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return value


def check_queries(hidden: Tensor, chunk_len: int, hidden_size: int) -> None:
    if hidden.ndim != 3 or hidden.shape[1] != chunk_len or hidden.shape[2] != hidden_size:
        raise ValueError(
            f"hidden: expected query hidden states (B, {chunk_len}, {hidden_size}), got {tuple(hidden.shape)}"
        )


class ChunkHead(nn.Module):
    """Base of the action heads: the sizes every head checks, and the optional proprio conditioning.

    Subclasses call :meth:`_set_sizes` first in ``__init__``, create ``self.proprio_proj`` (a ``Linear`` from
    ``proprio_dim``, or None when ``proprio_dim`` is 0) where their parameter order puts it, end with
    :meth:`_set_trunk` (the residual blocks and the output layer every head shares), and add the projection to
    their hidden states with :meth:`_add_proprio`.
    """

    proprio_proj: nn.Module | None
    blocks: nn.Sequential
    out: nn.Sequential

    def _set_sizes(self, hidden_size: int, chunk_len: int, action_dim: int, proprio_dim: int) -> None:
        """Check and keep the sizes (positive ints; ``proprio_dim >= 0``), naming the argument on error."""
        self.hidden_size = check_positive("hidden_size", hidden_size)
        self.chunk_len = check_positive("chunk_len", chunk_len)
        self.action_dim = check_positive("action_dim", action_dim)
        if proprio_dim < 0:
            raise ValueError(f"proprio_dim: expected >= 0, got {proprio_dim!r}")
        self.proprio_dim = proprio_dim

    def _set_trunk(self, mlp_dim: int, num_blocks: int) -> None:
        """``num_blocks`` residual MLP blocks of width ``mlp_dim``, then LayerNorm + Linear to ``action_dim``."""
        self.blocks = nn.Sequential(*[ResidualMLPBlock(mlp_dim, mlp_dim) for _ in range(num_blocks)])
        self.out = nn.Sequential(nn.LayerNorm(mlp_dim), nn.Linear(mlp_dim, self.action_dim))

    def _add_proprio(self, h: Tensor, proprio: Tensor | None) -> Tensor:
        """``h`` (B, T, D) plus the projected proprio (B, P), broadcast over the T steps; ``h`` without proprio."""
        if self.proprio_proj is None:
            return h
        if proprio is None:
            raise ValueError(f"proprio: this head expects proprio of dim {self.proprio_dim}, got None")
        return h + self.proprio_proj(proprio.to(h.dtype)).unsqueeze(1)
