"""PI-style flow-matching action head.

Training (pi0 convention): sample a time t from a Beta(1.5, 1) law mapped to [time_eps, 1], which puts
more mass near t = 1 (the noisy end), build ``x_t = t * noise + (1 - t) * actions`` and regress the
velocity ``noise - actions``. Inference integrates ``dx/dt = v(x_t, t)`` from pure noise at t = 1 to t = 0
with a few Euler steps (10 by default).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lightning_vrob.heads._common import ChunkHead, check_positive, check_queries
from lightning_vrob.heads.registry import register_head


def time_embedding(t: Tensor, dim: int, max_period: float = 100.0) -> Tensor:
    """Sinusoidal embedding of t in [0, 1], shape (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[:, None] * freqs[None] * 2 * math.pi
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1)
    return nn.functional.pad(emb, (0, dim - emb.shape[-1]))


@register_head("flow")
class FlowMatchingHead(ChunkHead):
    """Flow-matching head conditioned on the per-step action-query hidden states.

    Args:
        hidden_size: width of the backbone's query hidden states.
        chunk_len: number of action steps T.
        action_dim: action dimension A.
        proprio_dim: proprio dimension, 0 to ignore.
        mlp_dim: width of the velocity MLP.
        num_blocks: residual blocks.
        num_inference_steps: Euler steps at inference.
        beta_a, beta_b: parameters of the Beta law of training times (pi0: 1.5, 1.0).
        time_eps: times are mapped to [time_eps, 1] so the target stays defined.

    Example:
        >>> import torch
        >>> head = FlowMatchingHead(hidden_size=16, chunk_len=8, action_dim=7, num_inference_steps=4)
        >>> head.predict(torch.randn(2, 8, 16), generator=torch.Generator().manual_seed(0)).shape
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
        num_inference_steps: int = 10,
        beta_a: float = 1.5,
        beta_b: float = 1.0,
        time_eps: float = 1e-3,
    ) -> None:
        super().__init__()
        self._set_sizes(hidden_size, chunk_len, action_dim, proprio_dim)
        self.num_inference_steps = check_positive("num_inference_steps", num_inference_steps)
        if beta_a <= 0 or beta_b <= 0:
            raise ValueError(f"beta_a/beta_b: expected > 0, got {beta_a!r}, {beta_b!r}")
        if not 0.0 <= time_eps < 1.0:
            raise ValueError(f"time_eps: expected in [0, 1), got {time_eps!r}")
        self.beta_a, self.beta_b, self.time_eps = beta_a, beta_b, time_eps
        self.cond = nn.Linear(hidden_size, mlp_dim)
        self.act_in = nn.Linear(action_dim, mlp_dim)
        self.time_in = nn.Linear(mlp_dim, mlp_dim)
        self.proprio_proj = nn.Linear(proprio_dim, mlp_dim) if proprio_dim else None
        self._set_trunk(mlp_dim, num_blocks)
        self._mlp_dim = mlp_dim

    def velocity(self, hidden: Tensor, x_t: Tensor, t: Tensor, proprio: Tensor | None = None) -> Tensor:
        """Predicted velocity (B, T, A) at noisy chunk ``x_t`` and times ``t`` (B,)."""
        check_queries(hidden, self.chunk_len, self.hidden_size)
        h = self.cond(hidden) + self.act_in(x_t.to(hidden.dtype))
        h = h + self.time_in(time_embedding(t, self._mlp_dim).to(h.dtype)).unsqueeze(1)
        return self.out(self.blocks(self._add_proprio(h, proprio)))

    def sample_times(self, n: int, device: torch.device, generator: torch.Generator | None = None) -> Tensor:
        """Training times: Beta(beta_a, beta_b) mapped to [time_eps, 1]."""
        # Beta via two Gamma draws so an explicit generator can be used (torch.distributions has none).
        ga = torch._standard_gamma(torch.full((n,), self.beta_a), generator=generator)
        gb = torch._standard_gamma(torch.full((n,), self.beta_b), generator=generator)
        u = ga / (ga + gb)
        return (self.time_eps + (1 - self.time_eps) * u).to(device)

    def loss(
        self,
        hidden: Tensor,
        actions: Tensor,
        proprio: Tensor | None = None,
        reduction: str = "mean",
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Flow-matching MSE on the velocity; ``reduction="none"`` gives (B,)."""
        b = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, dtype=torch.float32).to(actions.device)
        t = self.sample_times(b, actions.device, generator)
        a = actions.float()
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * a
        v = self.velocity(hidden, x_t, t, proprio).float()
        per_sample = (v - (noise - a)).pow(2).mean(dim=(1, 2))
        return per_sample.mean() if reduction == "mean" else per_sample

    @torch.no_grad()
    def predict(
        self, hidden: Tensor, proprio: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Euler integration from noise (t=1) to the action chunk (t=0); returns (B, T, A) float32."""
        b = hidden.shape[0]
        x = torch.randn((b, self.chunk_len, self.action_dim), generator=generator).to(hidden.device)
        dt = 1.0 / self.num_inference_steps
        for i in range(self.num_inference_steps):
            t = torch.full((b,), 1.0 - i * dt, device=hidden.device)
            x = x - dt * self.velocity(hidden, x, t, proprio).float()
        return x
