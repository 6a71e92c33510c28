"""Building blocks shared by the action heads."""

from __future__ import annotations

import torch
from torch import Tensor, nn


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
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return value


def check_queries(hidden: Tensor, chunk_len: int, hidden_size: int) -> None:
    if hidden.ndim != 3 or hidden.shape[1] != chunk_len or hidden.shape[2] != hidden_size:
        raise ValueError(
            f"hidden: expected query hidden states (B, {chunk_len}, {hidden_size}), got {tuple(hidden.shape)}"
        )
