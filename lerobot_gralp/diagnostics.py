"""Diagnostics of a trained GRALP model on dataset batches (no env needed).

* :func:`reconstruction_errors`: how well the deterministic DDIM decode reproduces dataset chunks from the
  posterior latent, the prior mean, and a shuffled (wrong) latent. A decoder that ignores z scores the
  same for all three (posterior collapse); a useful one is much worse with the shuffled latent. It also
  reports the error's systematic part (the offset every chunk shares) and decodes the posterior latent from
  zeros instead of the fixed ``decode_noise`` starts (deterministic starts are discussed in
  ``docs/method.md``).
* :func:`latent_sensitivity`: mean ||Delta a|| of the decoded chunk against ||Delta z|| for random latent
  directions, the quantity of the paper's Fig. 3 (Z-force keeps it from collapsing to ~0).
* :func:`critic_summary`: conservative critic values on dataset latents vs perturbed latents.

All errors are in normalised action units (MIN_MAX: [-1, 1]), per action dimension and step.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .modeling_gralp import GralpPolicy


def _current_segment(policy: GralpPolicy, batch: dict[str, Tensor]):
    w = policy._window(batch)
    last = policy.config.planner_context - 1
    return w, w.boundary[:, last], w.seg_states[:, last], w.seg_actions[:, last], w.action_is_pad[:, last]


@torch.no_grad()
def reconstruction_errors(policy: GralpPolicy, batch: dict[str, Tensor], seed: int = 0) -> dict[str, float]:
    """Action errors of decoded chunks on a preprocessed batch.

    ``mse_posterior`` / ``mse_prior`` / ``mse_shuffled``: MSE for the posterior mean, the prior mean and a
    shuffled latent, decoded as at acting time. ``offset_posterior``: RMS over the chunk's (step, action)
    entries of the batch-mean error for the posterior latent, the part of the error that repeats in every
    chunk (``decode_starts`` shrinks it). ``mse_zero_start``: the posterior latent decoded from x_K = 0.
    """
    _, s, states, actions, pad = _current_segment(policy, batch)
    posterior = policy.cdae.posterior(states, actions, pad).mean
    prior = policy.cdae.prior(s).mean
    perm = torch.randperm(len(s), generator=torch.Generator().manual_seed(seed)).to(s.device)
    valid = ~pad
    out = {"action_variance": actions[valid].var(dim=0).mean().item()}
    for name, z in (("posterior", posterior), ("prior", prior), ("shuffled", posterior[perm])):
        err = policy.cdae.decode(s, z) - actions
        out[f"mse_{name}"] = err.pow(2).mean(dim=-1)[valid].mean().item()
        if name == "posterior":
            w = valid.unsqueeze(-1).to(err.dtype)
            offset = (err * w).sum(dim=0) / w.sum(dim=0).clamp(min=1.0)  # (H, A)
            out["offset_posterior"] = offset.pow(2).mean().sqrt().item()
    zeros = torch.zeros_like(policy.cdae.decode_noise[:1])
    err = (policy.cdae.decode(s, posterior, starts=zeros) - actions).pow(2).mean(dim=-1)
    out["mse_zero_start"] = err[valid].mean().item()
    return out


@torch.no_grad()
def latent_sensitivity(policy: GralpPolicy, batch: dict[str, Tensor], radii=(0.25, 0.5, 1.0, 2.0),
                       seed: int = 0) -> dict[float, float]:
    """{||Delta z||: mean ||Delta a||_2 over the chunk} around each sample's posterior latent."""
    _, s, states, actions, pad = _current_segment(policy, batch)
    z = policy.cdae.posterior(states, actions, pad).mean
    base = policy.cdae.decode(s, z)
    g = torch.Generator().manual_seed(seed)
    direction = torch.randn(z.shape, generator=g).to(z.device)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    return {r: (policy.cdae.decode(s, z + r * direction) - base).flatten(1).norm(dim=-1).mean().item()
            for r in radii}


@torch.no_grad()
def critic_summary(policy: GralpPolicy, batch: dict[str, Tensor], noise_std: float = 0.5, seed: int = 0
                   ) -> dict[str, float]:
    """Mean min(Q1, Q2) on dataset latents and on Gaussian perturbations of them, and mean V."""
    _, s, states, actions, pad = _current_segment(policy, batch)
    z = policy.cdae.posterior(states, actions, pad).mean
    g = torch.Generator().manual_seed(seed)
    z_off = z + noise_std * torch.randn(z.shape, generator=g).to(z.device)
    return {
        "q_dataset": policy.critic.q_min(s, z).mean().item(),
        "q_perturbed": policy.critic.q_min(s, z_off).mean().item(),
        "v": policy.critic.v(s).mean().item(),
    }
