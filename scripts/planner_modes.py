#!/usr/bin/env python
"""Where the planner puts its Gaussian (or its mixture's components) among the data's strategies.

    python scripts/planner_modes.py --model runs/models/can_varied_test/defaults/seed0 \\
        --repo-id local/can-varied --root runs/bench_data/can-varied [--json results/X/planner_modes.json]

For a ``gralp-collect --varied`` dataset, whose per-episode styles ``meta/gralp.json`` records
(``stats.styles``: ``top``, or ``side`` with a waypoint on the -y or +y side of the object), this reads the
held-out episodes of the model's training record (``train_config.json`` beside it, as ``gralp-diagnose``
does) at every chunk boundary (every H-th frame), and, separately, at each episode's first boundary, where
the state does not tell the strategies apart. Per strategy it prints the mean over those boundaries of

* ``|z_D - m|``: the distance from the data's latent (the posterior mean of the chunk that follows) to the
  planner's mean ``m`` (its heaviest component's, the latent "Critic Ignore" decodes), and ``nearest``: to
  the nearest component CEM may choose; both in units of the data latents' spread (their RMS distance from
  their mean over all the held-out boundaries, the same unit in every row);
* the decode error (MSE per step, normalised actions) of the chunk from ``z_D``, from ``m``, and from the
  latent CEM picks (``cem``; CEM's draws seeded once with ``--seed``);
* for a mixture, the share of boundaries where the heaviest component weighs >= 0.95 (``collapsed``).

The planner's context is the data's, as in training (the states and posterior latents of the episode's own
previous chunks, "teacher forcing"), not what a rollout would have executed: this measures how the planner
fits the data's skills where the data are, not what it does once a rollout has left them. A single Gaussian
fitted to several strategies puts ``m`` between them: far from every ``z_D``, decoding none of the chunks.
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
    return "side, -y" if style["via_y"] < 0 else "side, +y"


@torch.no_grad()
def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True,
                        help="a saved policy folder (scripts/sweep.py --save .../VARIANT/seedK)")
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--seed", type=int, default=0, help="seed of CEM's draws")
    parser.add_argument("--json", metavar="PATH", help="also write what is printed to this JSON file")
    args = parser.parse_args(argv)

    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gralp import diagnostics
    from lerobot_gralp.cem import eligible_components, mixture_cem_refine
    from lerobot_gralp.modeling_gralp import GralpPolicy
    from lerobot_gralp.planner import heaviest_component, plan_components
    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    styles = json.loads((Path(args.root) / "meta" / "gralp.json").read_text())["stats"].get("styles")
    if not styles:
        raise SystemExit(f"{args.root}/meta/gralp.json has no stats.styles: not a gralp-collect --varied dataset")
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    held_out, is_held_out, how = diagnostics.held_out_episodes(
        diagnostics.training_record(args.model), args.repo_id, args.root, list(dataset.meta.episodes["tasks"]))
    print(f"episodes: {how}")
    policy = GralpPolicy.from_pretrained(args.model, dataset_meta=dataset.meta).eval()
    c = policy.config
    if c.use_rtg:
        raise SystemExit(f"{args.model}: use_rtg=True models need the return-to-go token, which this script "
                         "does not build")
    pre, _ = make_pre_post_processors(c, pretrained_path=args.model)
    windows = InMemoryWindows(dataset, policy_delta_indices(c, dataset), episodes=held_out)
    spans = [torch.arange(int(windows.ep_start[e]), int(windows.ep_end[e]), c.horizon) for e in held_out]
    frames = torch.cat(spans)
    first = torch.cat([torch.arange(len(span)) == 0 for span in spans])
    labels = [strategy_of(styles[e]) for e, span in zip(held_out, spans, strict=True) for _ in range(len(span))]

    w = policy._window(pre(windows.get(frames)))
    last = c.planner_context - 1  # the current segment (at an episode's first, the tokens before it are padding)
    z = policy.encode_window(w)
    weights, means, stds = (x[:, last] for x in plan_components(policy.plan_over_window(w, z)))
    s, z_data = w.boundary[:, last], z[:, last]
    actions, valid = w.seg_actions[:, last], (~w.action_is_pad[:, last]).float()
    (heaviest,) = heaviest_component(weights, means)
    eligible = eligible_components(weights, c.planner_min_component_weight)
    dist = (means - z_data[:, None]).norm(dim=-1).masked_fill(~eligible, float("inf"))  # (N, K)
    torch.manual_seed(args.seed)
    z_cem, _ = mixture_cem_refine(lambda cand: policy.critic.q_min_candidates(s, cand), weights, means, stds,
                                  c.cem_iterations, c.cem_population, c.cem_elite_fraction, c.cem_min_std,
                                  c.planner_min_component_weight)
    spread = (z_data - z_data.mean(0)).pow(2).sum(-1).mean().sqrt()

    def mse(latent):
        err = (policy.cdae.decode(s, latent) - actions).pow(2).mean(-1)
        return (err * valid).sum(1) / valid.sum(1)

    per_boundary = {"dist_mean": (heaviest - z_data).norm(dim=-1) / spread, "dist_nearest": dist.min(1).values / spread,
                    "mse_posterior": mse(z_data), "mse_mean": mse(heaviest), "mse_cem": mse(z_cem),
                    "collapsed": (weights.max(dim=1).values >= 0.95).float() if c.planner_components > 1
                    else torch.full_like(s[:, 0], float("nan"))}
    nearest = dist.argmin(dim=1)
    out = {"model": args.model, "planner_components": c.planner_components, "held_out": held_out,
           "held_out_is_held_out": is_held_out, "boundaries": len(frames), "latent_spread": float(spread),
           "weights_mean": weights.mean(0).tolist(), "rows": []}
    print(f"{args.model}: planner_components={c.planner_components}, {len(held_out)} episodes, {len(frames)} chunk "
          f"boundaries, mean mixing weights {[round(x, 2) for x in out['weights_mean']]}, latent spread {spread:.3f}")
    print(f"{'boundaries':10s} {'strategy':9s} {'n':>3s} {'|z_D-m|':>8s} {'nearest':>8s} {'mse z_D':>8s} "
          f"{'mse m':>8s} {'mse cem':>8s} {'collapsed':>9s}  nearest component")
    for subset, mask in (("all", torch.ones_like(first)), ("first", first)):
        for label in sorted(set(labels)):
            pick = mask & torch.tensor([lab == label for lab in labels])
            row = {"boundaries": subset, "strategy": label, "n": int(pick.sum()),
                   **{k: float(v[pick].mean()) for k, v in per_boundary.items()},
                   "nearest_component": dict(Counter(int(k) for k in nearest[pick]))}
            out["rows"].append(row)
            print(f"{subset:10s} {label:9s} {row['n']:3d} {row['dist_mean']:8.2f} {row['dist_nearest']:8.2f} "
                  f"{row['mse_posterior']:8.3f} {row['mse_mean']:8.3f} {row['mse_cem']:8.3f} "
                  f"{row['collapsed']:9.2f}  {row['nearest_component']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
