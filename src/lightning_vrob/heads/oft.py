"""OFT-style action head: an MLP regressing a continuous action chunk with an L1 loss.

Each of the ``chunk_len`` action-query hidden states of the backbone predicts one step of the chunk in
parallel (OpenVLA-OFT's parallel decoding): a shared residual MLP, optionally conditioned on proprio.
"""

from __future__ import annotations

from torch import Tensor, nn

from lightning_vrob.heads._common import ChunkHead, check_queries
from lightning_vrob.heads.registry import register_head


@register_head("oft")
class OFTHead(ChunkHead):
    """Parallel-decoding MLP head with an L1 objective.

    Args:
        hidden_size: width of the backbone's query hidden states.
        chunk_len: number of action steps T (one query per step).
        action_dim: action dimension A.
        proprio_dim: proprio dimension P, or 0 to ignore proprio.
        mlp_dim: width of the residual MLP.
        num_blocks: number of residual blocks.

    Example:
        >>> import torch
        >>> head = OFTHead(hidden_size=16, chunk_len=8, action_dim=7)
        >>> head.predict(torch.randn(2, 8, 16)).shape
        torch.Size([2, 8, 7])
    """

    def __init__(
        self,
        hidden_size: int,
        chunk_len: int = 8,
        action_dim: int = 7,
        proprio_dim: int = 0,
        mlp_dim: int = 512,
        num_blocks: int = 2,
    ) -> None:
        super().__init__()
        self._set_sizes(hidden_size, chunk_len, action_dim, proprio_dim)
        self.proprio_proj = nn.Linear(proprio_dim, hidden_size) if proprio_dim else None
        self.inp = nn.Linear(hidden_size, mlp_dim)
        self._set_trunk(mlp_dim, num_blocks)

    def forward(self, hidden: Tensor, proprio: Tensor | None = None) -> Tensor:
        check_queries(hidden, self.chunk_len, self.hidden_size)
        return self.out(self.blocks(self.inp(self._add_proprio(hidden, proprio))))

    def loss(self, hidden: Tensor, actions: Tensor, proprio: Tensor | None = None, reduction: str = "mean") -> Tensor:
        """L1 loss between the predicted and target (normalised) chunk; ``reduction="none"`` gives (B,)."""
        pred = self(hidden, proprio).float()
        per_sample = (pred - actions.float()).abs().mean(dim=(1, 2))
        return per_sample.mean() if reduction == "mean" else per_sample

    def predict(self, hidden: Tensor, proprio: Tensor | None = None) -> Tensor:
        """Predicted normalised chunk (B, T, A)."""
        return self(hidden, proprio).float()
