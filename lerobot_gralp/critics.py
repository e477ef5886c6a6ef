"""Stage 2 critics: conservative value learning in latent space (Sec. 3.4, Eq. 8-11).

The latent MDP: a skill z chosen at s_t runs H decoded actions, earning R_H = sum_h gamma^h r_{t+h} and
landing in s_{t+H}. The critics are trained on encoded dataset transitions (s, z, R_H, s_{t+H}); the
decoder is never used to make training transitions.

* :class:`LatentCritic`: Q1(s, z), Q2(s, z) and V(s) heads on one shared state trunk ("Two Q-networks and a
  value network share a common representation").
* Losses, one function each: :func:`h_step_target` (Eq. 8), :func:`expectile_value_loss`
  (Eq. 11 with Algorithm 1 line 14), :func:`conservative_gap` and :func:`cql_q_loss` (Eq. 10), and
  :func:`cql_proposals` (mu(z)).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn
from torch.distributions import Independent

from .nn_utils import Mish, mlp, sample_n


class LatentCritic(nn.Module):
    """Shared trunk phi(s); heads Q_i([phi(s), z]) and V(phi(s)).

    Each of Q1, Q2 and V is an MLP of ``num_layers`` linear layers of width ``hidden_dim`` (the paper's
    "3-layer MLPs, width 256") whose first layer, the trunk phi(s) = Mish(LN(W s)), is shared by all three
    ("share a common representation"); z joins at the second layer. So each head adds ``num_layers - 1``
    linear layers (``num_layers - 2`` hidden ones) on top of the trunk.
    """

    def __init__(self, state_dim: int, latent_dim: int, hidden_dim: int, num_layers: int):
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"LatentCritic needs num_layers >= 2 (a shared trunk layer and an output layer); "
                             f"got {num_layers}")
        hidden = [hidden_dim] * (num_layers - 2)
        self.trunk = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.LayerNorm(hidden_dim), Mish())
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

    def q_min_candidates(self, state: Tensor, z: Tensor) -> Tensor:
        """min(Q1, Q2) of N candidate latents per state: state (B, S), z (B, N, Dz) -> (B, N).

        The same values as ``q_min`` on the state repeated N times, computed for CEM without repeating it:
        the trunk phi(s) and the state's share of each head's first layer, W [phi(s); z] + b =
        (W_phi phi(s) + b) + W_z z, are computed once per state, and only W_z z per candidate.
        """
        phi = self.trunk(state)
        qs = []
        for head in (self.q1, self.q2):
            first, rest = head[0], head[1:]
            w_phi, w_z = first.weight.split([phi.shape[-1], z.shape[-1]], dim=1)
            h = F.linear(phi, w_phi, first.bias).unsqueeze(1) + F.linear(z, w_z)
            qs.append(rest(h).squeeze(-1))
        return torch.minimum(*qs)

    def v(self, state: Tensor) -> Tensor:
        return self.v_head(self.trunk(state)).squeeze(-1)


def h_step_target(rewards: Tensor, reward_is_pad: Tensor, v_next: Tensor, ends_terminal: Tensor,
                  ends_timeout: Tensor, discount: float) -> tuple[Tensor, Tensor]:
    """Eq. 8, y = R_{t:t+H-1} + gamma^H V(s_{t+H}) with R = sum_h gamma^h r_{t+h}, at episode ends too.

    rewards, reward_is_pad: (..., H); v_next: (...) the target V at the window's s_{t+H}, which LeRobot
    clamps to the episode's last frame s_{E-1} when the episode ends inside the segment after n steps:

    * no end inside the segment: y = sum_{h<H} gamma^h r + gamma^H V(s_{t+H});
    * terminal (``ends_terminal``): y = sum_{h<n} gamma^h r, the terminal state is worth 0;
    * time-out (``ends_timeout``): the state after the last action was never recorded, so the segment is cut
      one step short and bootstraps from the last recorded state: y = sum_{h<n-1} gamma^h r + gamma^{n-1}
      V(s_{E-1}), an identity for V. (Bootstrapping gamma^n V(s_{E-1}) after all n rewards would count
      r_{E-1} twice and make the last frame a self-loop with fixed point r_{E-1} / (1 - gamma).) A segment
      that starts on the last frame (n = 1) then says nothing and gets weight 0.

    Returns (y, weight), weight 0 where the segment carries no information.
    """
    horizon = rewards.shape[-1]
    steps = torch.arange(horizon, device=rewards.device)
    n_valid = (~reward_is_pad).sum(dim=-1)
    n = torch.where(ends_timeout, n_valid - 1, n_valid)
    counted = (steps < n.unsqueeze(-1)).to(rewards.dtype)
    powers = discount ** steps.to(rewards.dtype)
    r_h = (rewards * counted * powers).sum(dim=-1)
    bootstrap = (~ends_terminal).to(rewards.dtype)
    y = r_h + bootstrap * discount ** n.to(rewards.dtype) * v_next
    weight = (n > 0).to(rewards.dtype)
    return y, weight


def expectile_value_loss(v: Tensor, q_target: Tensor, expectile: float, weight: Tensor) -> Tensor:
    """Eq. 11 / Algorithm 1 l.14: expectile regression of V(s) towards min(Q1, Q2)(s, z_D).

    L = |tau - 1(u < 0)| u^2 with u = Q - V, averaged with per-sample ``weight`` (0 for padding).
    """
    u = q_target - v
    w = torch.where(u < 0, 1.0 - expectile, expectile)
    return (weight * w * u.pow(2)).sum() / weight.sum().clamp(min=1.0)


#: The sources of mu(z) :func:`cql_proposals` draws from, in the order it draws them.
PROPOSAL_SOURCES = ("perturbed", "prior", "head")


def cql_proposals(z_data: Tensor, prior: Independent, proposal: Independent, n: int, noise_std: float,
                  sources: tuple[str, ...] = PROPOSAL_SOURCES) -> Tensor:
    """Samples of mu(z) (Sec. 3.4): (..., n len(sources), Dz), n from each source in ``sources``, in the order of
    :data:`PROPOSAL_SOURCES`:

    * ``"perturbed"``: Gaussian perturbations of the encoder latent, z_D + noise_std * eps,
    * ``"prior"``: local variations of dataset skills: samples of the state prior p(z|s), which is trained to
      cover the skills the dataset shows at s,
    * ``"head"``: samples of the proposal head trained to match the planner.
    """
    drawn = []
    if "perturbed" in sources:
        drawn.append(z_data.unsqueeze(-2) + noise_std * torch.randn(
            *z_data.shape[:-1], n, z_data.shape[-1], device=z_data.device))
    if "prior" in sources:
        drawn.append(sample_n(prior, n))
    if "head" in sources:
        drawn.append(sample_n(proposal, n))
    return torch.cat(drawn, dim=-2).detach()


def support_closeness(proposals: Tensor, z_data: Tensor, state: Tensor, valid: Tensor, latent_width: float,
                      state_width: float) -> Tensor:
    """How close each proposal of mu(z) lies to the data's support at its state: (B, L, M) in [0, 1].

    proposals: (B, L, M, Dz), z_data: (B, L, Dz) the batch's data latents, state: (B, L, S) their states,
    valid: (B, L) (padding is no data). d_ij = max_b k_s(s_i, s_b) k_z(z_ij, z_b) over the batch's data
    latents b, with Gaussian kernels k(x, x') = exp(-|x - x'|^2 / (2 width^2)): 1 for a proposal on a data latent
    of the same state, 0 far from every data latent of every nearby state. The stage-2 loss leaves the proposals
    with d > 1/2 out of the conservative term (:func:`conservative_gap`'s ``on_support``: out of the soft maximum,
    or a hinge term of 0), so a proposal on another in-support skill of s (one the data show there) is not pushed
    down against this sample's reference (its data latent, or V(s) for ``"hinge_value"``), while one off the
    support still is.
    """
    zb, sb = z_data.flatten(0, 1), state.flatten(0, 1)  # (N, Dz), (N, S)
    exact = "donot_use_mm_for_euclid_dist"  # d = 1 on a data latent, not 1 - 1e-3 from the matmul's rounding
    near = torch.exp(-torch.cdist(sb, sb, compute_mode=exact).pow(2) / (2 * state_width**2))  # (N, N)
    near = near * valid.flatten().to(near.dtype)  # padding is no data
    b, length, m, dz = proposals.shape
    on = torch.exp(-torch.cdist(proposals.reshape(-1, dz), zb, compute_mode=exact).pow(2)
                   / (2 * latent_width**2)).view(b * length, m, -1)  # (N, M, N)
    return (near.unsqueeze(1) * on).amax(dim=-1).reshape(b, length, m)


def conservative_gap(q_data: Tensor, q_proposals: Tensor, estimator: str, temperature: float,
                     v_state: Tensor | None = None, on_support: Tensor | None = None) -> Tensor:
    """The bracket of Eq. 10, E_mu[Q(s, z)] - Q(s, z_D), per sample, in one of five estimators.

    q_data: (...), q_proposals: (..., M), v_state: (...) V(s) (``"hinge_value"`` only), on_support: (..., M)
    bool or None (every estimator but the mean: the proposals left out, those :func:`support_closeness` puts on
    the data's support; out of the soft maximum, or a hinge term of 0, still counted in the hinge's mean over M)
    -> (...). alpha times this is added to the TD loss
    (:func:`cql_q_loss`). What each estimator does to Q on the data (z_D), where the TD term pulls Q back with
    gradient (Q - y):

    * ``"mean"``: E_mu taken literally, the average over the proposals. Its gradient on Q(s, z_D) is -alpha
      whatever the proposals score, so each backup settles at Q = y + alpha, and through the bootstrapped
      target the excess compounds towards alpha / (1 - gamma^H).
    * ``"logsumexp"``: CQL(H)'s soft maximum (Kumar et al. 2020, Eq. 4) over the proposals and z_D,
      T log sum exp([Q_mu, Q_D] / T) - Q_D >= 0. Its gradient on Q(s, z_D) is -alpha (1 - p_D), p_D the
      softmax weight of z_D: each backup settles at y + alpha (1 - p_D), which also compounds. The push fades
      only once z_D beats every proposal by about T ln(M (1 - p_D) / p_D), so it does not fade in practice.
    * ``"logsumexp_detached"``: the same soft maximum with Q(s, z_D) detached: only the proposals are pushed,
      by (1 - p_D) in all, until the data latent dominates the soft maximum.
    * ``"hinge"``: mean_j max(0, Q(s, z_j) - Q(s, z_D)) with Q(s, z_D) detached: a proposal is pushed down
      only while it scores above the data latent of its own sample, and Q(s, z_D) gets no conservative
      gradient at all, so the TD fit alone sets it and its fixed point is the target y. The push stops once
      every proposal is at or below the data, so at that point the penalty also stops dragging Q(s, z_D)
      down through the network's generalisation.
    * ``"hinge_value"``: mean_j max(0, Q(s, z_j) - V(s)) with V(s) detached (the target critic's): the reference
      is the state's value, an upper expectile of the data's Q at s, instead of the sample's own z_D. A proposal
      is pushed down only while it scores above what the data reaches from s, so a better in-support latent
      than this sample's is not pushed down to this sample's value; Q(s, z_D) again gets no conservative
      gradient.
    """
    if on_support is not None and estimator not in SUPPORT_TEST_ESTIMATORS:
        raise ValueError(f"proposals on the support are left out by {SUPPORT_TEST_ESTIMATORS} only; got {estimator!r}")
    if estimator == "mean":
        return q_proposals.mean(dim=-1) - q_data
    if estimator == "hinge_value" and v_state is None:
        raise ValueError("the 'hinge_value' CQL estimator needs v_state, the state's value V(s)")
    if estimator in ("hinge", "hinge_value"):
        reference = q_data.detach() if estimator == "hinge" else v_state.detach()
        hinge = (q_proposals - reference.unsqueeze(-1)).clamp(min=0.0)
        if on_support is not None:  # left out: a term of 0, still counted in the mean over the M proposals
            hinge = hinge.masked_fill(on_support, 0.0)
        return hinge.mean(dim=-1)
    if estimator in SOFT_MAXIMUM_ESTIMATORS:
        data = q_data if estimator == "logsumexp" else q_data.detach()
        both = torch.cat([q_proposals, data.unsqueeze(-1)], dim=-1) / temperature
        if on_support is not None:  # left out: weight 0 (z_D itself always counts, so the sum stays > 0)
            both = both.masked_fill(torch.cat([on_support, torch.zeros_like(on_support[..., :1])], dim=-1),
                                    float("-inf"))
        return temperature * torch.logsumexp(both, dim=-1) - data
    raise ValueError(f"unknown CQL estimator {estimator!r}; expected one of {CQL_ESTIMATORS}")


#: The estimators :func:`conservative_gap` knows.
CQL_ESTIMATORS = ("hinge", "hinge_value", "logsumexp", "logsumexp_detached", "mean")
#: The estimators that take a soft maximum over the proposals.
SOFT_MAXIMUM_ESTIMATORS = ("logsumexp", "logsumexp_detached")
#: The estimators that can leave the proposals on the data's support out (``on_support``): all but the mean.
SUPPORT_TEST_ESTIMATORS = ("hinge", "hinge_value", *SOFT_MAXIMUM_ESTIMATORS)


def cql_q_loss(q_data: Tensor, y: Tensor, gap: Tensor | None, alpha: float, weight: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 10 for one Q_i: alpha * gap + 1/2 E[(Q_i(s, z_D) - y)^2].

    q_data: (...), y: (...) (already detached), gap: (...) from :func:`conservative_gap` or None (no CQL),
    weight: (...) 0 for padding. Returns (loss, td_term, mean gap) for logging.
    """
    denom = weight.sum().clamp(min=1.0)
    td = 0.5 * (weight * (q_data - y).pow(2)).sum() / denom
    if gap is None:
        return td, td.detach(), torch.zeros((), device=q_data.device)
    gap_mean = (weight * gap).sum() / denom
    return alpha * gap_mean + td, td.detach(), gap_mean.detach()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o, tau)
