"""Small building blocks shared by the CDAE, the critics and the planner."""

from __future__ import annotations

import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn
from torch.distributions import Independent, Normal


def mlp(in_dim: int, hidden: list[int], out_dim: int, layer_norm: bool = True) -> nn.Sequential:
    """Linear -> [LayerNorm] -> Mish for each hidden width, then a Linear to ``out_dim``."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers.append(nn.Linear(d, h))
        if layer_norm:
            layers.append(nn.LayerNorm(h))
        layers.append(nn.Mish())
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def diag_gaussian(mean: Tensor, std: Tensor) -> Independent:
    """A diagonal Gaussian over the last dimension (log_prob and KL summed over it)."""
    return Independent(Normal(mean, std, validate_args=False), 1, validate_args=False)


def gaussian_head(params: Tensor, min_std: float) -> Independent:
    """Split (..., 2D) network outputs into a mean and a softplus std floored at ``min_std``."""
    mean, raw = params.chunk(2, dim=-1)
    return diag_gaussian(mean, F.softplus(raw) + min_std)


def detached(dist: Independent) -> Independent:
    return diag_gaussian(dist.mean.detach(), dist.stddev.detach())


def sample_n(dist: Independent, n: int) -> Tensor:
    """n reparameterised samples per distribution, sample axis second to last: (..., n, D)."""
    return dist.rsample((n,)).movedim(0, -2)
