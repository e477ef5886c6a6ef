"""Stage 2 planner: a causal Transformer over chunk-boundary tokens, trained by AWR (Eq. 11-12).

Token j (j = 0..L-1, L = ``planner_context``; token L-1 is "now") sums embeddings of

* the state s_j at the j-th chunk boundary,
* the skill z_{j-1} executed since the previous boundary (a learned "no skill" embedding for the first
  token of the window and right after an episode start),
* optionally a return-to-go value (``use_rtg``),
* a learned position.

Each token attends to itself and the earlier, non-padded tokens, and outputs a Gaussian over the next skill
z_j. Training teaches every position at once (as in Decision Transformer); acting reads the last one.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.distributions import Independent, kl_divergence

from .nn_utils import gaussian_head, mlp


class CausalPlanner(nn.Module):
    def __init__(self, state_dim: int, latent_dim: int, d_model: int, num_layers: int, num_heads: int,
                 context: int, dropout: float, use_rtg: bool, min_std: float):
        super().__init__()
        self.context, self.num_heads, self.use_rtg, self.min_std = context, num_heads, use_rtg, min_std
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
        self.head = mlp(d_model, [d_model], 2 * latent_dim)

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
                rtg: Tensor | None = None) -> Independent:
        """states (B, L, S), prev_skills (B, L, Dz), has_prev_skill / is_pad (B, L) bool, rtg (B, L) ->
        Gaussian over z_j at every position (batch shape (B, L))."""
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
        return gaussian_head(self.head(self.norm(h)), self.min_std)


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


def awr_planner_loss(plan: Independent, z_data: Tensor, weights: Tensor, behaviour: Independent,
                     kl_weight: float, valid: Tensor) -> tuple[Tensor, Tensor]:
    """AWR likelihood with KL regularisation toward the behaviour distribution (Sec. 3.4):

    L = E[ w * -log pi(z_D | context) ] + kl_weight * E[ KL(pi(. | context) || p_omega(. | s)) ]

    over valid (non-padded) positions; ``weights`` and ``behaviour`` carry no gradient.
    Returns (loss, mean KL).
    """
    v = valid.to(z_data.dtype)
    denom = v.sum().clamp(min=1.0)
    nll = -plan.log_prob(z_data)
    kl = kl_divergence(plan, behaviour)
    loss = (v * (weights * nll + kl_weight * kl)).sum() / denom
    return loss, (v * kl).sum().detach() / denom


def proposal_matching_loss(proposal: Independent, plan: Independent, valid: Tensor) -> Tensor:
    """KL(pi || g): the proposal head g(z|s) follows the (detached) planner."""
    v = valid.to(plan.mean.dtype)
    return (v * kl_divergence(plan, proposal)).sum() / v.sum().clamp(min=1.0)
