"""Small building blocks shared by the CDAE, the critics and the planner."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal


class Mish(nn.Mish):
    """Mish, x tanh(softplus(x)); in eval mode on large inputs computed as x n / (n + 2), n = e^x (e^x + 2).

    The two are the same function (tanh(log(1 + e^x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1)); they differ in
    float rounding only (< 2e-6 here). PyTorch's CPU kernel evaluates three transcendental functions per element
    (about 10 ns each on this project's CPU), which dominated CEM's candidate scoring at batch 10; the form with
    one exponential is 2-4x faster on tensors of thousands of elements and slower on small ones, where
    dispatching its six kernels costs more. Training (``self.training``) and anything that records gradients
    use PyTorch's kernel, so training's numbers do not change. For x > 20, n / (n + 2) is 1 in float32; the
    clamp keeps e^x finite.
    """

    #: inputs with fewer elements use PyTorch's kernel
    MIN_NUMEL = 4096

    def forward(self, x: Tensor) -> Tensor:
        if self.training or torch.is_grad_enabled() or x.numel() < self.MIN_NUMEL:
            return F.mish(x, inplace=self.inplace)
        return mish_one_exp(x)


def mish_one_exp(x: Tensor) -> Tensor:
    """Mish with one exponential (see :class:`Mish`)."""
    n = torch.exp(x.clamp(max=20.0))
    n.mul_(n + 2.0)
    return n.div_(n + 2.0).mul_(x)


def mlp(in_dim: int, hidden: list[int], out_dim: int, layer_norm: bool = True) -> nn.Sequential:
    """Linear -> [LayerNorm] -> Mish for each hidden width, then a Linear to ``out_dim``."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers.append(nn.Linear(d, h))
        if layer_norm:
            layers.append(nn.LayerNorm(h))
        layers.append(Mish())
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


def gaussian_mixture(logits: Tensor, mean: Tensor, std: Tensor) -> MixtureSameFamily:
    """A mixture of diagonal Gaussians: ``logits`` (..., K) mixing weights, ``mean`` / ``std`` (..., K, D)."""
    return MixtureSameFamily(Categorical(logits=logits, validate_args=False), diag_gaussian(mean, std),
                             validate_args=False)


def detached(dist: Independent | MixtureSameFamily) -> Independent | MixtureSameFamily:
    """The same distribution with its parameters cut from the graph."""
    if isinstance(dist, MixtureSameFamily):
        comp = dist.component_distribution
        return gaussian_mixture(dist.mixture_distribution.logits.detach(), comp.mean.detach(), comp.stddev.detach())
    return diag_gaussian(dist.mean.detach(), dist.stddev.detach())


def sample_n(dist: Independent, n: int) -> Tensor:
    """n reparameterised samples per distribution, sample axis second to last: (..., n, D)."""
    return dist.rsample((n,)).movedim(0, -2)
