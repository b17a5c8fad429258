"""Embodiment-specific layers of the GR00T N1.5 action head (docs/reference/groot_n15_action_head.md §2.1, §2.2).

Each embodiment slot has its own weights; a sample picks its slot by `embodiment_id`.
`W` is stored (in, out), the transpose of nn.Linear, as in the N1.5 checkpoint.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class CategorySpecificLinear(nn.Module):
    def __init__(self, num_categories: int, input_dim: int, output_dim: int, init_std: float | None = 0.02):
        super().__init__()
        std = 1.0 / math.sqrt(input_dim) if init_std is None else init_std  # None: fan-in
        self.W = nn.Parameter(std * torch.randn(num_categories, input_dim, output_dim))
        self.b = nn.Parameter(torch.zeros(num_categories, output_dim))

    def forward(self, x: Tensor, cat_ids: Tensor) -> Tensor:
        """x [B, T, in], cat_ids [B] long -> [B, T, out]."""
        # Each sample's W and b are picked by a one-hot matmul, not by W[cat_ids]: indexing's
        # backward is a scatter-add whose CPU kernel sums in thread-timing order (identical
        # 2-thread runs drifted apart by ~1e-7 from step 10). A matmul sums in a fixed order,
        # and 1 * w + 0 * others is w, so the forward values are the same bits.
        onehot = F.one_hot(cat_ids, self.W.shape[0]).to(self.W.dtype)  # [B, C]
        weight = (onehot @ self.W.flatten(1)).view(-1, *self.W.shape[1:])  # [B, in, out]
        return torch.bmm(x, weight.to(x.dtype)) + (onehot @ self.b).to(x.dtype).unsqueeze(1)


class CategorySpecificMLP(nn.Module):
    """layer1 -> ReLU -> layer2."""

    def __init__(
        self,
        num_categories: int,
        input_dim: int,
        hidden_dim: int,
        output_dim: int,
        init_std: float | None = 0.02,
    ):
        super().__init__()
        self.layer1 = CategorySpecificLinear(num_categories, input_dim, hidden_dim, init_std)
        self.layer2 = CategorySpecificLinear(num_categories, hidden_dim, output_dim, init_std)

    def forward(self, x: Tensor, cat_ids: Tensor) -> Tensor:
        return self.layer2(F.relu(self.layer1(x, cat_ids)), cat_ids)


def sinusoidal_encoding(timesteps: Tensor, dim: int) -> Tensor:
    """timesteps [B, T] -> [B, T, dim]; dim/2 frequencies exp(-i ln(1e4) / (dim/2)), order [sin, cos]."""
    half = dim // 2
    exponent = -torch.arange(half, dtype=torch.float32, device=timesteps.device) * (math.log(10000.0) / half)
    freqs = timesteps.float().unsqueeze(-1) * exponent.exp()  # (B, T, half)
    return torch.cat([torch.sin(freqs), torch.cos(freqs)], dim=-1)


class MultiEmbodimentActionEncoder(nn.Module):
    """(noisy actions [B, H, A], bucket tau [B]) -> [B, H, D]: W3(swish(W2([W1(a), sin(tau)])))."""

    def __init__(
        self, action_dim: int, hidden_size: int, num_embodiments: int, init_std: float | None = 0.02
    ):
        super().__init__()
        self.hidden_size = hidden_size
        self.W1 = CategorySpecificLinear(num_embodiments, action_dim, hidden_size, init_std)
        self.W2 = CategorySpecificLinear(num_embodiments, 2 * hidden_size, hidden_size, init_std)
        self.W3 = CategorySpecificLinear(num_embodiments, hidden_size, hidden_size, init_std)

    def forward(self, actions: Tensor, timesteps: Tensor, cat_ids: Tensor) -> Tensor:
        B, H, _ = actions.shape
        a_emb = self.W1(actions, cat_ids)  # (B, H, D)
        tau_emb = sinusoidal_encoding(timesteps[:, None].expand(B, H), self.hidden_size).to(a_emb.dtype)
        x = self.W2(torch.cat([a_emb, tau_emb], dim=-1), cat_ids)  # (B, H, D)
        return self.W3(F.silu(x), cat_ids)  # swish = SiLU
