#!/usr/bin/env python
"""Side-by-side speed of GRALP and LeRobot's own diffusion policy on the same dataset and machine.

    python scripts/benchmark_speed.py --repo-id local/lift --root data/lift [--steps 20] [--batch-size 64] \\
        [--diffusion '{"num_inference_steps": 10, "noise_scheduler_type": "DDIM"}']

Both policies are built by LeRobot's factory from the same dataset metadata, fed by LeRobotDataset with
their own delta windows, and timed in one process, one after the other:

* training: data loading and one optimizer update (forward, backward, step) per batch; GRALP is timed in
  both stages,
* acting: ``select_action`` latency on one observation, averaged over whole chunks (GRALP plans once per H
  calls: planner + CEM + DDIM decode; diffusion denoises once per ``n_action_steps`` calls).

The printed ratios (GRALP / diffusion) are the numbers to quote; absolute times depend on the machine.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def build(policy_type: str, repo_id: str, root: str, overrides: dict):
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    cfg = make_policy_config(policy_type, device="cpu", push_to_hub=False, **overrides)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, dataset, policy, pre, post


def time_training(policy, dataset, pre, steps: int, batch_size: int) -> tuple[float, float]:
    """Median seconds per batch for (data loading, update)."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=0,
                                         drop_last=True)
    params = policy.get_optim_params()
    optimizer = torch.optim.Adam(params if isinstance(params, list) else list(params), lr=1e-4)
    policy.train()
    load_times, update_times = [], []
    it = iter(loader)
    for _ in range(steps + 2):  # the first two are warm-up
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        batch = pre(batch)
        t1 = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        if hasattr(policy, "update"):
            policy.update()
        t2 = time.perf_counter()
        load_times.append(t1 - t0)
        update_times.append(t2 - t1)
    med = lambda xs: sorted(xs[2:])[len(xs[2:]) // 2]  # noqa: E731
    return med(load_times), med(update_times)


@torch.no_grad()
def time_acting(policy, dataset, pre, chunk: int, n_chunks: int) -> float:
    """Mean seconds per select_action call over ``n_chunks`` whole chunks of ``chunk`` calls."""
    policy.eval()
    policy.reset()
    raw = {k: v for k, v in dataset.hf_dataset[0].items() if k.startswith("observation.")}
    obs = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in raw.items()}
    for _ in range(chunk):  # warm-up chunk
        policy.select_action(pre(dict(obs)))
    t0 = time.perf_counter()
    for _ in range(n_chunks * chunk):
        policy.select_action(pre(dict(obs)))
    return (time.perf_counter() - t0) / (n_chunks * chunk)


def main() -> None:
    import lerobot_policy_gralp  # noqa: F401  (registers --policy.type=gralp)

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--steps", type=int, default=20, help="timed training steps per policy and stage")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--chunks", type=int, default=5, help="timed action chunks per policy")
    parser.add_argument("--diffusion", default="{}",
                        help='JSON DiffusionConfig overrides, e.g. \'{"num_inference_steps": 10, '
                             '"noise_scheduler_type": "DDIM"}\' (default: LeRobot\'s defaults)')
    args = parser.parse_args()
    torch.manual_seed(0)

    rows = {}
    cfg, ds, gralp, pre, _ = build("gralp", args.repo_id, args.root, {"stage1_steps": args.steps + 2})
    rows["gralp stage 1"] = time_training(gralp, ds, pre, args.steps, args.batch_size)
    rows["gralp stage 2"] = time_training(gralp, ds, pre, args.steps, args.batch_size)
    gralp_act = time_acting(gralp, ds, pre, cfg.horizon, args.chunks)
    gralp_chunk = cfg.horizon

    dcfg, dds, diffusion, dpre, _ = build("diffusion", args.repo_id, args.root, json.loads(args.diffusion))
    rows["diffusion"] = time_training(diffusion, dds, dpre, args.steps, args.batch_size)
    diff_act = time_acting(diffusion, dds, dpre, dcfg.n_action_steps, args.chunks)

    n_params = {name: sum(p.numel() for p in pol.parameters())
                for name, pol in (("gralp", gralp), ("diffusion", diffusion))}
    print(f"\nbatch size {args.batch_size}, {args.steps} timed steps each, CPU threads {torch.get_num_threads()}")
    print(f"parameters: gralp {n_params['gralp'] / 1e6:.1f}M, diffusion {n_params['diffusion'] / 1e6:.1f}M "
          f"(overrides {args.diffusion})")
    print(f"{'policy':<16}{'load s/batch':>14}{'update s/batch':>16}")
    for name, (load, upd) in rows.items():
        print(f"{name:<16}{load:>14.4f}{upd:>16.4f}")
    d_load, d_upd = rows["diffusion"]
    for stage in ("gralp stage 1", "gralp stage 2"):
        load, upd = rows[stage]
        print(f"ratio {stage} / diffusion: loading {load / d_load:.3g}x, update {upd / d_upd:.3g}x "
              f"(diffusion's update takes {d_upd / upd:.3g}x as long)")
    print(f"select_action mean s/call: gralp {gralp_act:.5f} (plans every {gralp_chunk}), "
          f"diffusion {diff_act:.5f} (plans every {dcfg.n_action_steps})")
    print(f"ratio gralp / diffusion select_action: {gralp_act / diff_act:.3g}x "
          f"(diffusion takes {diff_act / gralp_act:.3g}x as long per call)")


if __name__ == "__main__":
    main()
