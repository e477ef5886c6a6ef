"""Stage 2 critics: conservative value learning in latent space (Sec. 3.4, Eq. 8-11).

The latent MDP: a skill z chosen at s_t runs H decoded actions, earning R_H = sum_h gamma^h r_{t+h} and
landing in s_{t+H}. The critics are trained on encoded dataset transitions (s, z, R_H, s_{t+H}); the
decoder is never used to make training transitions.

* :class:`LatentCritic`: Q1(s, z), Q2(s, z) and V(s) heads on one shared state trunk ("Two Q-networks and a
  value network share a common representation").
* Losses, one function each: :func:`h_step_return`, :func:`td_target` (Eq. 8), :func:`expectile_value_loss`
  (Eq. 11 with Algorithm 1 line 14), :func:`cql_q_loss` (Eq. 10), and :func:`cql_proposals` (mu(z)).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.distributions import Independent

from .nn_utils import mlp, sample_n


class LatentCritic(nn.Module):
    """Shared trunk phi(s); heads Q_i([phi(s), z]) and V(phi(s)).

    The trunk is one hidden layer of width ``hidden_dim``; each head is an MLP with ``num_layers`` linear
    layers (``num_layers - 1`` hidden layers of width ``hidden_dim``).
    """

    def __init__(self, state_dim: int, latent_dim: int, hidden_dim: int, num_layers: int):
        super().__init__()
        hidden = [hidden_dim] * (num_layers - 1)
        self.trunk = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Mish())
        self.q1 = mlp(hidden_dim + latent_dim, hidden, 1)
        self.q2 = mlp(hidden_dim + latent_dim, hidden, 1)
        self.v_head = mlp(hidden_dim, hidden, 1)

    def q(self, state: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """state (..., S), z (..., Dz) with matching leading dims -> (Q1, Q2), each (...)."""
        h = torch.cat([self.trunk(state), z], dim=-1)
        return self.q1(h).squeeze(-1), self.q2(h).squeeze(-1)

    def q_min(self, state: Tensor, z: Tensor) -> Tensor:
        """min(Q1, Q2), the conservative score used for advantages and by CEM."""
        return torch.minimum(*self.q(state, z))

    def v(self, state: Tensor) -> Tensor:
        return self.v_head(self.trunk(state)).squeeze(-1)


def h_step_return(rewards: Tensor, reward_is_pad: Tensor, discount: float) -> tuple[Tensor, Tensor]:
    """R_{t:t+H-1} = sum_h gamma^h r_{t+h} over the rewards inside the episode.

    rewards, reward_is_pad: (..., H). Returns (R_H, n_valid) where n_valid counts the steps before the
    episode ended (H when it did not end inside the segment).
    """
    horizon = rewards.shape[-1]
    powers = discount ** torch.arange(horizon, device=rewards.device, dtype=rewards.dtype)
    valid = (~reward_is_pad).to(rewards.dtype)
    return (rewards * valid * powers).sum(dim=-1), valid.sum(dim=-1)


def td_target(r_h: Tensor, v_next: Tensor, n_valid: Tensor, bootstrap: Tensor, discount: float) -> Tensor:
    """Eq. 8: y = R_H + gamma^n V(s_{t+n}) where n = H unless the episode ended inside the segment.

    ``bootstrap`` is False where the episode ended in a terminal state inside the segment (then V of the
    terminal is 0). After a time-out, V is taken at the last recorded state, n steps after s_t.
    """
    return r_h + bootstrap.to(r_h.dtype) * discount**n_valid * v_next


def expectile_value_loss(v: Tensor, q_target: Tensor, expectile: float, weight: Tensor) -> Tensor:
    """Eq. 11 / Algorithm 1 l.14: expectile regression of V(s) towards min(Q1, Q2)(s, z_D).

    L = |tau - 1(u < 0)| u^2 with u = Q - V, averaged with per-sample ``weight`` (0 for padding).
    """
    u = q_target - v
    w = torch.where(u < 0, 1.0 - expectile, expectile)
    return (weight * w * u.pow(2)).sum() / weight.sum().clamp(min=1.0)


def cql_proposals(z_data: Tensor, prior: Independent, proposal: Independent, n: int, noise_std: float) -> Tensor:
    """Samples of mu(z) (Sec. 3.4): (..., 3n, Dz).

    * Gaussian perturbations of the encoder latent: z_D + noise_std * eps,
    * local variations of dataset skills: samples of the state prior p(z|s), which is trained to cover
      the skills the dataset shows at s,
    * samples of the proposal head trained to match the planner.
    """
    perturbed = z_data.unsqueeze(-2) + noise_std * torch.randn(
        *z_data.shape[:-1], n, z_data.shape[-1], device=z_data.device
    )
    return torch.cat([perturbed, sample_n(prior, n), sample_n(proposal, n)], dim=-2).detach()


def cql_q_loss(q_data: Tensor, q_proposals: Tensor, y: Tensor, alpha: float, weight: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 10 for one Q_i: alpha (E_mu[Q_i(s, z)] - E_D[Q_i(s, z_D)]) + 1/2 E[(Q_i(s, z_D) - y)^2].

    q_data: (...), q_proposals: (..., M), y: (...) (already detached), weight: (...) 0 for padding.
    Returns (loss, td_term, conservative_gap) for logging.
    """
    denom = weight.sum().clamp(min=1.0)
    td = 0.5 * (weight * (q_data - y).pow(2)).sum() / denom
    gap = (weight * (q_proposals.mean(dim=-1) - q_data)).sum() / denom
    return alpha * gap + td, td.detach(), gap.detach()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o, tau)
