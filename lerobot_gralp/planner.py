"""Stage 2 planner: a causal Transformer over chunk-boundary tokens, trained by AWR (Eq. 11-12).

Token j (j = 0..L-1, L = ``planner_context``; token L-1 is "now") sums embeddings of

* the state s_j at the j-th chunk boundary,
* the skill z_{j-1} executed since the previous boundary (a learned "no skill" embedding for the first
  token of the window and right after an episode start),
* optionally a return-to-go value (``use_rtg``),
* a learned position.

Each token attends to itself and the earlier, non-padded tokens, and outputs a Gaussian over the next skill
z_j. Training teaches every position at once (as in Decision Transformer); acting reads the last one.

With ``components`` K > 1 the output is a mixture of K Gaussians instead (``GralpConfig.planner_components``):
where the data hold several distinct skills at one state (two strategies of a human-like demonstrator), the
AWR fit of one Gaussian puts its mean between them, on a latent no demonstration used, and its std over all
of them; a mixture gives each strategy its own component, and CEM then searches inside each component
(:func:`lerobot_gralp.cem.mixture_cem_refine`). K = 1 is the paper's Gaussian, with the same weights and numbers.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn
from torch.distributions import Independent, MixtureSameFamily, kl_divergence

from .nn_utils import diag_gaussian, gaussian_head, gaussian_mixture, mlp

Plan = Independent | MixtureSameFamily


class CausalPlanner(nn.Module):
    def __init__(self, state_dim: int, latent_dim: int, d_model: int, num_layers: int, num_heads: int,
                 context: int, dropout: float, use_rtg: bool, min_std: float, components: int = 1):
        super().__init__()
        self.context, self.num_heads, self.use_rtg, self.min_std = context, num_heads, use_rtg, min_std
        self.components, self.latent_dim = components, latent_dim
        self.state_emb = nn.Linear(state_dim, d_model)
        self.skill_emb = nn.Linear(latent_dim, d_model)
        self.no_skill = nn.Parameter(torch.zeros(d_model))
        self.rtg_emb = nn.Linear(1, d_model) if use_rtg else None
        self.pos_emb = nn.Parameter(torch.zeros(context, d_model))
        nn.init.normal_(self.pos_emb, std=0.02)
        layer = nn.TransformerEncoderLayer(d_model, num_heads, dim_feedforward=4 * d_model, dropout=dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        # K = 1: (mean, raw std); K > 1: K mixing logits, then K (mean, raw std) pairs
        self.head = mlp(d_model, [d_model], 2 * latent_dim if components == 1 else components * (2 * latent_dim + 1))

    def attention_mask(self, is_pad: Tensor) -> Tensor:
        """(B * heads, L, L) boolean mask, True = blocked: causal, and no attending to padded tokens.

        A token always sees itself, so rows of padded tokens are never empty (no NaNs); their outputs are
        ignored by the losses.
        """
        b, length = is_pad.shape
        idx = torch.arange(length, device=is_pad.device)
        future = idx[None, :] > idx[:, None]  # (L, L)
        blocked = future[None] | is_pad[:, None, :]  # (B, L, L)
        blocked = blocked & ~torch.eye(length, dtype=torch.bool, device=is_pad.device)[None]
        return blocked.repeat_interleave(self.num_heads, dim=0)

    def forward(self, states: Tensor, prev_skills: Tensor, has_prev_skill: Tensor, is_pad: Tensor,
                rtg: Tensor | None = None) -> Plan:
        """states (B, L, S), prev_skills (B, L, Dz), has_prev_skill / is_pad (B, L) bool, rtg (B, L) ->
        Gaussian (a mixture of ``components`` Gaussians) over z_j at every position (batch shape (B, L))."""
        length = states.shape[1]
        if length > self.context:
            raise ValueError(f"planner got {length} tokens but its context is {self.context}")
        skill = torch.where(has_prev_skill[..., None], self.skill_emb(prev_skills), self.no_skill)
        x = self.state_emb(states) + skill + self.pos_emb[self.context - length:]
        if self.use_rtg:
            if rtg is None:
                raise ValueError("use_rtg=True but no return-to-go was given to the planner")
            x = x + self.rtg_emb(rtg.unsqueeze(-1))
        h = self.transformer(x, mask=self.attention_mask(is_pad))
        out = self.head(self.norm(h))
        if self.components == 1:
            return gaussian_head(out, self.min_std)
        logits, params = out.split([self.components, self.components * 2 * self.latent_dim], dim=-1)
        mean, raw = params.unflatten(-1, (self.components, 2 * self.latent_dim)).chunk(2, dim=-1)
        return gaussian_mixture(logits, mean, F.softplus(raw) + self.min_std)


def plan_components(plan: Plan) -> tuple[Tensor, Tensor, Tensor]:
    """A plan as mixture components: weights (..., K), means and stds (..., K, Dz); K = 1 for a Gaussian."""
    if isinstance(plan, MixtureSameFamily):
        comp = plan.component_distribution
        return plan.mixture_distribution.probs, comp.mean, comp.stddev
    return torch.ones_like(plan.mean[..., :1]), plan.mean.unsqueeze(-2), plan.stddev.unsqueeze(-2)


def heaviest_component(weights: Tensor, *per_component: Tensor) -> list[Tensor]:
    """Each tensor of ``per_component`` (B, K, ...) at each row's heaviest component (B, ...): a plan's mean,
    or std, as one Gaussian (the component "Critic Ignore" decodes)."""
    rows, heaviest = torch.arange(len(weights), device=weights.device), weights.argmax(dim=1)
    return [x[rows, heaviest] for x in per_component]


def plan_kl(plan: Plan, other: Independent) -> Tensor:
    """KL(plan || other) for a Gaussian plan; for a mixture, the upper bound sum_k pi_k KL(N_k || other)
    (KL is convex in its first argument), which has a closed form where the mixture's KL has none."""
    if not isinstance(plan, MixtureSameFamily):
        return kl_divergence(plan, other)
    weights, _, _ = plan_components(plan)
    other_k = diag_gaussian(other.mean.unsqueeze(-2), other.stddev.unsqueeze(-2))  # broadcast over components
    return (weights * kl_divergence(plan.component_distribution, other_k)).sum(dim=-1)


class ProposalHead(nn.Module):
    """g(z | s): a state-only Gaussian trained to match the planner; one of CQL's proposal sources."""

    def __init__(self, state_dim: int, latent_dim: int, hidden_dim: int, min_std: float):
        super().__init__()
        self.net = mlp(state_dim, [hidden_dim, hidden_dim], 2 * latent_dim)
        self.min_std = min_std

    def forward(self, state: Tensor) -> Independent:
        return gaussian_head(self.net(state), self.min_std)


def awr_weights(advantage: Tensor, temperature: float, clip: float) -> Tensor:
    """Eq. 12: w = exp(A / tau), clipped above at ``clip``."""
    return torch.exp(advantage / temperature).clamp(max=clip)


def awr_planner_loss(plan: Plan, z_data: Tensor, weights: Tensor, behaviour: Independent,
                     kl_weight: float, valid: Tensor) -> tuple[Tensor, Tensor]:
    """AWR likelihood with KL regularisation toward the behaviour distribution (Sec. 3.4):

    L = E[ w * -log pi(z_D | context) ] + kl_weight * E[ KL(pi(. | context) || p_omega(. | s)) ]

    over valid (non-padded) positions (for a mixture planner the KL is :func:`plan_kl`'s bound); ``weights`` and
    ``behaviour`` carry no gradient.
    Returns (loss, mean KL).
    """
    v = valid.to(z_data.dtype)
    denom = v.sum().clamp(min=1.0)
    nll = -plan.log_prob(z_data)
    kl = plan_kl(plan, behaviour)
    loss = (v * (weights * nll + kl_weight * kl)).sum() / denom
    return loss, (v * kl).sum().detach() / denom


def proposal_matching_loss(proposal: Independent, plan: Plan, valid: Tensor) -> Tensor:
    """KL(pi || g): the proposal head g(z|s) follows the (detached) planner (for a mixture planner,
    :func:`plan_kl`'s bound, whose minimiser g is the mixture's mean and per-dimension variance)."""
    v = valid.to(proposal.mean.dtype)
    return (v * plan_kl(plan, proposal)).sum() / v.sum().clamp(min=1.0)
