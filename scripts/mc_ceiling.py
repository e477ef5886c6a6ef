#!/usr/bin/env python
"""How well can any critic rank held-out chunks by their Monte-Carlo return? A k-NN reference for q_mc_spearman.

    python scripts/mc_ceiling.py --repo-id local/lift-mixed --root runs/data/lift-mixed

``gralp-diagnose`` reports the Spearman correlation between the critic's min(Q1, Q2) on held-out chunks and
the discounted Monte-Carlo return G of the same chunk starts. Where outcomes depend on what happens after the
chunk (noisy data: the same state succeeds in one episode and fails in another), no function of the chunk can
rank single-episode returns well. This script measures that ceiling without any GRALP model: it fits a k-NN
regression of G on the chunk (the standardised state, and the state with the chunk's H actions) on the
training episodes and reports its Spearman correlation with G on the held-out episodes (LeRobot's
``eval_split`` rule, as training uses). Returns use the discount and episode-end rules of the critic's target
(``lerobot_gralp.diagnostics.discounted_returns``).
"""

from __future__ import annotations

import argparse

import torch
from scipy.stats import spearmanr


def main() -> None:
    from lerobot.datasets import LeRobotDataset

    from lerobot_gralp import protocol
    from lerobot_gralp.diagnostics import discounted_returns
    from lerobot_gralp.windows import whole_columns

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--eval-split", type=float, default=protocol.EVAL_SPLIT)
    parser.add_argument("--discount", type=float, default=0.99)
    parser.add_argument("--horizon", type=int, default=8, help="actions per chunk (H)")
    parser.add_argument("--k", type=int, nargs="+", default=[1, 10, 50])
    args = parser.parse_args()

    dataset = LeRobotDataset(args.repo_id, root=args.root)
    keys = [k for k in ("observation.state", "observation.environment_state")
            if k in dataset.hf_dataset.column_names]
    columns = [*keys, "action", "episode_index", "next.reward", "next.done"]
    table = whole_columns(dataset, columns)
    state = torch.cat([table[k].float() for k in keys], -1)
    actions = table["action"].float()
    episode = table["episode_index"].long().view(-1)
    rewards = table["next.reward"].float().view(-1)
    done = table["next.done"].bool().view(-1)
    n_ep = int(episode.max()) + 1
    ends = torch.as_tensor(dataset.meta.episodes["dataset_to_index"]) - 1
    terminal = done[ends]
    returns = discounted_returns(rewards, episode, terminal, args.discount)
    train, held = protocol.split_episodes(list(dataset.meta.episodes["tasks"]), args.eval_split)
    # the chunk: each frame's state and its next H actions (repeating the episode's last action past its end)
    idx = torch.arange(len(episode))[:, None] + torch.arange(args.horizon)[None]
    idx = torch.minimum(idx, ends[episode][:, None])
    chunk = actions[idx].flatten(1)
    is_train, is_held = torch.isin(episode, torch.tensor(train)), torch.isin(episode, torch.tensor(held))
    last_timeout = torch.zeros_like(is_train)
    last_timeout[ends[~terminal]] = True  # frames the critic's target never trains (as gralp-diagnose leaves them out)
    is_held &= ~last_timeout
    print(f"{args.repo_id}: {n_ep} episodes ({int(terminal.sum())} terminal), {len(held)} held out: "
          f"{int(is_held.sum())} held-out chunks, mean G {returns[is_held].mean():.3f}")
    for name, x in (("state", state), ("state + H actions", torch.cat([state, chunk], -1))):
        mean, std = x[is_train].mean(0), x[is_train].std(0).clamp(min=1e-6)
        z = (x - mean) / std
        dist = torch.cdist(z[is_held], z[is_train])
        for k in args.k:
            nearest = dist.topk(k, largest=False).indices
            pred = returns[is_train][nearest].mean(-1)
            rho = spearmanr(pred.numpy(), returns[is_held].numpy()).statistic
            print(f"k-NN on {name:18s} k={k:3d}: Spearman(prediction, G) = {rho:.3f}")


if __name__ == "__main__":
    main()
