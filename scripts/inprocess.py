"""Train GRALP in this process on in-memory windows, for the mechanism figures (``scripts/fig_*.py``).

The same model, losses and optimizer preset as ``lerobot-train --policy.type=gralp``, with batches cut by
``lerobot_gralp.windows.InMemoryWindows`` (LeRobotDataset's windows, ~10x faster to draw on a CPU), and the
episode split of ``lerobot-train --dataset.eval_split`` (``lerobot_gralp.protocol``): figures that measure
the model on data use the held-out episodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch


@dataclass
class Data:
    """A LeRobotDataset with its training / held-out episode split."""

    dataset: object
    train_episodes: list[int]
    held_out: list[int]

    @property
    def meta(self):
        return self.dataset.meta


def load(repo_id: str, root: str, eval_split: float = 0.1) -> Data:
    from lerobot.datasets import LeRobotDataset

    from lerobot_gralp.protocol import split_episodes

    dataset = LeRobotDataset(repo_id, root=root)
    train, held_out = split_episodes(dataset.meta.episodes["tasks"], eval_split)
    return Data(dataset, train, held_out)


def build(data: Data, seed: int, **overrides):
    """A fresh GRALP policy (torch seeded with ``seed`` first) and its pre/post processors, on the CPU."""
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    torch.manual_seed(seed)
    cfg = make_policy_config("gralp", device="cpu", push_to_hub=False, **overrides)
    policy = make_policy(cfg, ds_meta=data.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=data.meta.stats)
    return policy, pre, post


def windows(policy, data: Data, episodes: list[int] | None = None):
    """In-memory windows of the policy's delta indices, sampled from ``episodes`` (default: the training ones)."""
    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    episodes = data.train_episodes if episodes is None else episodes
    return InMemoryWindows(data.dataset, policy_delta_indices(policy.config, data.dataset), episodes=episodes)


def optimizer(policy):
    """GRALP's optimizer preset (Adam, clipped per parameter group), as lerobot-train builds it."""
    return policy.config.get_optimizer_preset().build(policy.get_optim_params())


def train(policy, pre, optimizer, batches, steps: range, batch_size: int, generator: torch.Generator,
          name: str = "", log_every: int = 500) -> float:
    """Optimizer steps ``steps`` as lerobot-train takes them (forward, backward, ``optimizer`` step, ``update()``;
    the step counter in the policy switches stage 1 -> 2); returns the seconds taken."""
    policy.train()
    start = time.perf_counter()
    for step in steps:
        loss, info = policy.forward(pre(batches.sample(batch_size, generator)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        if log_every and (step + 1) % log_every == 0:
            print(f"[{name}] step {step + 1} {time.perf_counter() - start:.0f}s loss {loss.item():.4f}", flush=True)
    policy.eval()
    return time.perf_counter() - start
