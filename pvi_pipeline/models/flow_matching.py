"""Flow-matching pieces of GR00T N1.5 (docs/reference/groot_n15_action_head.md §2.5). t = 1 is clean data.

x_t = (1 - t) eps + t a, target velocity v = a - eps, t = (s - u) / s with u ~ Beta(alpha, beta),
integer bucket tau = long(t * buckets) (truncation toward 0) feeds both time embeddings.
"""

from __future__ import annotations

import torch
from torch import Tensor


def sample_time(
    batch_size: int,
    *,
    alpha: float,
    beta: float,
    noise_s: float,
    device: torch.device | str = "cpu",
    generator: torch.Generator | None = None,
) -> Tensor:
    """t [B] float32 in [(s - 1) / s, 1]; skewed toward small t (the noisy end) for alpha > beta.

    For beta == 1 (N1.5) Beta(alpha, 1) is sampled exactly by inverse CDF, u = U^(1/alpha), so a
    `generator` makes it reproducible; other betas use torch.distributions (global RNG).
    """
    if beta == 1.0:
        uniform = torch.rand(batch_size, generator=generator, device=device)
        u = uniform.pow(1.0 / alpha)
    else:
        dist = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))
        u = dist.sample((batch_size,)).to(device)
    return (noise_s - u) / noise_s


def time_bucket(t: Tensor, num_buckets: int) -> Tensor:
    """Continuous t [B] -> integer bucket [B] long, truncated toward zero (t = -0.0009 -> 0), as N1.5."""
    return (t * num_buckets).long()


def interpolate(action: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """(x_t, target velocity), both shaped like action [B, H, A]; t [B]."""
    t = t.to(action.dtype)[:, None, None]
    return (1 - t) * noise + t * action, action - noise


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """sum(mask * (pred - target)^2) / sum(mask): every real element weighs the same."""
    mask = mask.float()
    return ((pred.float() - target.float()) ** 2 * mask).sum() / mask.sum().clamp_min(1.0)
