"""Batched Cross-Entropy Method in latent space (Sec. 3.4, acting).

Starting from the planner's Gaussian, each iteration samples a population of latents per env, scores
them with a critic, and refits the Gaussian to the elites. The highest-scoring latent seen over all
iterations is returned (the planner mean is always a candidate, so CEM can only improve on it under the
critic's score).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


@torch.no_grad()
def cem_refine(
    score: Callable[[Tensor], Tensor],
    mean: Tensor,
    std: Tensor,
    iterations: int,
    population: int,
    elite_fraction: float,
    min_std: float,
) -> tuple[Tensor, Tensor]:
    """Refine latents with CEM.

    Args:
        score: maps candidates (B, N, D) to scores (B, N); higher is better.
        mean, std: (B, D) initial Gaussian (the planner's proposal).
        iterations: CEM rounds (the paper uses 3).
        population: candidates sampled per round and env.
        elite_fraction: share of the population refitted each round (at least one elite).
        min_std: floor of the standard deviation, in every round including the first.

    Returns:
        (best latent (B, D), its score (B,)).
    """
    b, d = mean.shape
    n_elites = max(1, int(round(elite_fraction * population)))
    std = std.clamp(min=min_std)  # the planner's std can be far below the floor (AWR sharpens it)
    best_z = mean.clone()
    best_score = score(mean.unsqueeze(1)).squeeze(1)
    for _ in range(iterations):
        candidates = mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(b, population, d, device=mean.device)
        scores = score(candidates)  # (B, N)
        top_scores, top_idx = scores.topk(n_elites, dim=1)
        elites = candidates.gather(1, top_idx.unsqueeze(-1).expand(-1, -1, d))
        improved = top_scores[:, 0] > best_score
        best_z = torch.where(improved.unsqueeze(-1), elites[:, 0], best_z)
        best_score = torch.where(improved, top_scores[:, 0], best_score)
        mean = elites.mean(dim=1)
        std = elites.std(dim=1, unbiased=False).clamp(min=min_std) if n_elites > 1 else std.clamp(min=min_std)
    return best_z, best_score


def eligible_components(weights: Tensor, min_weight: float) -> Tensor:
    """(B, K) bool: the mixture components CEM may choose, those weighing at least ``min_weight`` and each
    row's heaviest one."""
    return (weights >= min_weight) | (weights == weights.max(dim=1, keepdim=True).values)


@torch.no_grad()
def mixture_cem_refine(
    score: Callable[[Tensor], Tensor],
    weights: Tensor,
    means: Tensor,
    stds: Tensor,
    iterations: int,
    population: int,
    elite_fraction: float,
    min_std: float,
    min_weight: float,
) -> tuple[Tensor, Tensor]:
    """CEM inside every component of a Gaussian mixture at once; the best latent over the components.

    One CEM over the whole mixture would refit a single Gaussian to elites drawn from several modes and put
    its mean between them; here each component keeps its own Gaussian (its own ``population`` per round, all
    B x K scored in one call), and the components are compared by their best scores. Components whose
    mixing weight is below ``min_weight`` are not chosen (the AWR fit leaves such components where no data
    pulled them, i.e. off the data's support, where the critic is untrained), except that the heaviest
    component always takes part. With one component this is :func:`cem_refine`, draw for draw.

    Args:
        score: maps candidates (B, N, D) to scores (B, N); higher is better.
        weights: (B, K) mixing weights; means, stds: (B, K, D) the components.
        min_weight: the smallest mixing weight a chosen component may have.
        iterations, population, elite_fraction, min_std: as :func:`cem_refine`, per component.

    Returns:
        (best latent (B, D), its score (B,)).
    """
    b, k, d = means.shape
    if k == 1:  # the paper's Gaussian planner: no components to compare
        return cem_refine(score, means[:, 0], stds[:, 0], iterations, population, elite_fraction, min_std)

    def score_components(candidates: Tensor) -> Tensor:  # (B * K, N, D) -> (B * K, N), one critic call
        n = candidates.shape[1]
        return score(candidates.reshape(b, k * n, d)).reshape(b * k, n)

    z, best = cem_refine(score_components, means.reshape(b * k, d), stds.reshape(b * k, d), iterations,
                         population, elite_fraction, min_std)
    z, best = z.view(b, k, d), best.view(b, k)
    choice = best.masked_fill(~eligible_components(weights, min_weight), float("-inf")).argmax(dim=1)
    return z[torch.arange(b, device=z.device), choice], best.gather(1, choice[:, None]).squeeze(1)
