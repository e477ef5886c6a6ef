#!/usr/bin/env python
"""Where the planner puts its Gaussian (or its mixture's components) among the data's strategies.

    python scripts/planner_modes.py --model runs/models/val_can_varied_mixture/mix4/seed0 \\
        --repo-id local/can-varied --root runs/bench_data/can-varied

For a ``gralp-collect --varied`` dataset, whose per-episode styles ``meta/gralp.json`` records
(``stats.styles``: ``top``, or ``side`` with a waypoint to the left or right of the object), this looks at the
first chunk boundary of every held-out episode (the episode split of ``lerobot_gralp.protocol``, as training
used it), where the state does not tell the strategies apart, or with ``--boundaries all`` at every H-th frame
of those episodes. Per strategy it prints the mean over these chunk boundaries of

* ``|z_D - m|``: the distance from the data's latent (the posterior mean of the chunk that follows) to the
  planner's mean ``m`` (its heaviest component's, the latent "Critic Ignore" decodes), and to the nearest
  component CEM may choose (``nearest``), in units of the posterior latents' spread at the same boundaries;
* the decode error (MSE per step, normalised actions) of the chunk from ``z_D``, from ``m``,
  and from the latent CEM picks (``cem``; seeded, as at acting time);
* which component is nearest to ``z_D`` (a mixture that separates the strategies gives each its own).

A single Gaussian fitted to several strategies puts ``m`` between them: far from every ``z_D`` and decoding
none of the chunks.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import torch


def strategy_of(style: dict) -> str:
    if style["strategy"] == "top":
        return "top"
    return "side, left" if style["via_y"] < 0 else "side, right"


@torch.no_grad()
def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True,
                        help="a saved policy folder (scripts/sweep.py --save .../VARIANT/seedK)")
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--eval-split", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0, help="seed of CEM's draws")
    parser.add_argument("--boundaries", choices=("first", "all"), default="first",
                        help="the first chunk boundary of each held-out episode, or every H-th frame of them")
    args = parser.parse_args(argv)

    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gralp.cem import mixture_cem_refine
    from lerobot_gralp.modeling_gralp import GralpPolicy
    from lerobot_gralp.planner import plan_components
    from lerobot_gralp.protocol import split_episodes
    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    styles = json.loads((Path(args.root) / "meta" / "gralp.json").read_text())["stats"].get("styles")
    if not styles:
        raise SystemExit(f"{args.root}/meta/gralp.json has no stats.styles: not a gralp-collect --varied dataset")
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    _, held_out = split_episodes(dataset.meta.episodes["tasks"], args.eval_split)
    policy = GralpPolicy.from_pretrained(args.model, dataset_meta=dataset.meta).eval()
    c = policy.config
    pre, _ = make_pre_post_processors(c, pretrained_path=args.model)
    windows = InMemoryWindows(dataset, policy_delta_indices(c, dataset), episodes=held_out)
    starts, ends = windows.ep_start[torch.as_tensor(held_out)], windows.ep_end[torch.as_tensor(held_out)]
    if args.boundaries == "first":
        frames, episode_of = starts, list(held_out)
    else:
        spans = [torch.arange(a, b, c.horizon) for a, b in zip(starts.tolist(), ends.tolist(), strict=True)]
        frames = torch.cat(spans)
        episode_of = [e for e, span in zip(held_out, spans, strict=True) for _ in range(len(span))]
    w = policy._window(pre(windows.get(frames)))
    last = c.planner_context - 1  # the current segment (at an episode's first, the tokens before it are padding)
    z = policy.encode_window(w)
    weights, means, stds = (x[:, last] for x in plan_components(policy.plan_over_window(w, z)))
    s, z_data = w.boundary[:, last], z[:, last]
    actions, valid = w.seg_actions[:, last], (~w.action_is_pad[:, last]).float()
    rows = torch.arange(len(s))
    heaviest = means[rows, weights.argmax(dim=1)]
    eligible = (weights >= c.planner_min_component_weight) | (weights == weights.max(dim=1, keepdim=True).values)
    dist = (means - z_data[:, None]).norm(dim=-1).masked_fill(~eligible, float("inf"))  # (N, K)
    nearest = dist.argmin(dim=1)
    torch.manual_seed(args.seed)
    z_cem, _ = mixture_cem_refine(lambda cand: policy.critic.q_min_candidates(s, cand), weights, means, stds,
                                  c.cem_iterations, c.cem_population, c.cem_elite_fraction, c.cem_min_std,
                                  c.planner_min_component_weight)
    spread = (z_data - z_data.mean(0)).norm(dim=-1).mean()

    def mse(latent):
        err = (policy.cdae.decode(s, latent) - actions).pow(2).mean(-1)
        return (err * valid).sum(1) / valid.sum(1)

    per_episode = {"dist_mean": (heaviest - z_data).norm(dim=-1) / spread, "dist_nearest": dist.min(1).values / spread,
                   "mse_posterior": mse(z_data), "mse_mean": mse(heaviest), "mse_cem": mse(z_cem)}
    labels = [strategy_of(styles[e]) for e in episode_of]
    out = {"model": args.model, "planner_components": c.planner_components, "held_out": held_out,
           "boundaries": args.boundaries,
           "latent_spread": float(spread), "weights_mean": weights.mean(0).tolist(), "by_strategy": {}}
    print(f"{args.model}: planner_components={c.planner_components}, {len(held_out)} held-out episodes, "
          f"{len(frames)} chunk boundaries ({args.boundaries}), "
          f"mean mixing weights {[round(x, 2) for x in out['weights_mean']]}, latent spread {spread:.3f}")
    print(f"{'strategy':12s} {'n':>2s} {'|z_D-m|':>8s} {'nearest':>8s} {'mse z_D':>8s} {'mse m':>8s} "
          f"{'mse cem':>8s}  nearest component")
    for label in sorted(set(labels)):
        pick = torch.tensor([lab == label for lab in labels])
        row = {k: float(v[pick].mean()) for k, v in per_episode.items()}
        row["n"] = int(pick.sum())
        row["nearest_component"] = dict(Counter(int(k) for k in nearest[pick]))
        out["by_strategy"][label] = row
        print(f"{label:12s} {row['n']:2d} {row['dist_mean']:8.2f} {row['dist_nearest']:8.2f} "
              f"{row['mse_posterior']:8.3f} {row['mse_mean']:8.3f} {row['mse_cem']:8.3f}  {row['nearest_component']}")
    return out


if __name__ == "__main__":
    main()
