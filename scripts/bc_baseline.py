#!/usr/bin/env python
"""The plain behaviour-cloning reference row of docs/RESULTS.md: an MLP from state to action, robomimic's BC.

    python scripts/bc_baseline.py --data lift-clean --seeds 0 1 2        # datasets of scripts/benchmark_tasks.py

What a practitioner tries first on low-dimensional state (robomimic's ``bc`` with its low-dim defaults: an MLP
with two hidden layers of 1024 ReLU units, Adam at lr 1e-4, batch 100, mean-squared error on the action), trained
in this process on the same features every benchmark method reads (``observation.state`` and
``observation.environment_state``, standardized by the training frames' mean and std) and on the same training
episodes (``--dataset.eval_split=0.1``: the last 10% held out); ``--normalize none`` feeds the features raw, as
robomimic does by default (``hdf5_normalize_obs = False``; some state dims vary by 5e-4 in this data, which
standardization magnifies; ``--std-floor`` bounds the std it divides by from below, as GRALP's
``state_std_floor`` does). ``--checkpoints`` evenly spaced checkpoints are each rolled out on validation
episodes (env seeds 100000 + i) in the env lerobot-eval builds for ``--env.type=robosuite``, with lerobot-eval's
observation mapping; the best one (ties: the later step) is rolled out on test episodes (200000 + i). The
record goes to ``results/bench_<data>/<name>__seed<k>.json`` in the row format of ``scripts/benchmark_tasks.py``
and ``scripts/results_table.py``; a finished record is not run again.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO))

from benchmark_tasks import DATASETS, STATE_KEYS, build_data, choose, write_record  # noqa: E402
from sweep import git_commit, roll_out  # noqa: E402


def load_frames(root: Path, episodes: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(observations, actions) of ``episodes``: the two state features concatenated, and the actions."""
    import pandas as pd

    frames = pd.concat([pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))])
    frames = frames[frames["episode_index"].isin(episodes)]
    obs = np.concatenate([np.stack(frames[k].to_numpy()) for k in STATE_KEYS], axis=1).astype(np.float32)
    return obs, np.stack(frames["action"].to_numpy()).astype(np.float32)


class BC(nn.Module):
    """robomimic's low-dim BC actor: (standardized) state -> MLP (1024, 1024, ReLU) -> action."""

    def __init__(self, obs_mean: np.ndarray, obs_std: np.ndarray, action_dim: int, hidden: int = 1024):
        """``obs_mean`` / ``obs_std``: the input standardization (zeros / ones: raw features)."""
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(obs_mean))
        self.register_buffer("std", torch.as_tensor(np.maximum(obs_std, 1e-6)))
        self.net = nn.Sequential(nn.Linear(len(obs_mean), hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, action_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net((obs - self.mean) / self.std)


def rollout(model: BC, task: str, first_seed: int, episodes: int) -> dict:
    """Success and length per episode in lerobot-eval's env for ``task``, episode i reset with ``first_seed + i``."""

    def act(batch: dict) -> np.ndarray:
        state = torch.cat([batch[k].float().reshape(1, -1) for k in STATE_KEYS], dim=1)
        return model(state)[0].clamp(-1.0, 1.0).numpy()

    successes, lengths, seconds = roll_out(task, first_seed, episodes, act)
    reached = [n for n, ok in zip(lengths, successes, strict=True) if ok]
    return {"successes": [int(s) for s in successes], "success": float(np.mean(successes)), "eval_s": seconds,
            "seeds": [first_seed, first_seed + episodes - 1], "episode_lengths": lengths,
            "steps_to_goal": float(np.mean(reached)) if reached else None}


def run(args, data: str, seed: int) -> None:
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_gralp import protocol

    spec = DATASETS[data]
    path = Path(args.results) / f"bench_{data}" / f"{args.name}__seed{seed}.json"
    if path.exists():
        print(f"{path} exists: skipped")
        return
    root = build_data(args, data)
    meta = LeRobotDatasetMetadata(spec.repo_id(data), root=root)
    train_eps, _ = protocol.split_episodes(list(meta.episodes["tasks"]), protocol.EVAL_SPLIT)
    obs, actions = load_frames(root, train_eps)
    std = obs.std(0)
    print(f"[{data} {args.name} seed {seed}] {len(obs)} training frames; smallest input stds: "
          + ", ".join(f"dim {d} {std[d]:.1e}" for d in np.argsort(std)[:4]), flush=True)
    torch.manual_seed(seed)
    if args.normalize == "mean_std":
        model = BC(obs.mean(0), np.maximum(std, args.std_floor), actions.shape[1])
    else:  # robomimic's default for low-dim BC: the features as they are
        model = BC(np.zeros(obs.shape[1], np.float32), np.ones(obs.shape[1], np.float32), actions.shape[1])
    optim = torch.optim.Adam(model.parameters(), lr=args.lr)
    obs_t, act_t = torch.as_tensor(obs), torch.as_tensor(actions)
    gen = torch.Generator().manual_seed(seed)
    every = args.steps // args.checkpoints
    snapshots, start, losses = {}, time.perf_counter(), []
    for step in range(1, args.steps + 1):
        idx = torch.randint(len(obs_t), (args.batch_size,), generator=gen)
        loss = nn.functional.mse_loss(model(obs_t[idx]), act_t[idx])
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(loss.item())
        if step % every == 0:
            snapshots[step] = copy.deepcopy(model.state_dict())
            print(f"[{data} {args.name} seed {seed}] step {step} loss {np.mean(losses[-every:]):.4f}", flush=True)
    train_s = time.perf_counter() - start
    validation = {}
    for step, state in snapshots.items():
        model.load_state_dict(state)
        validation[step] = rollout(model, spec.task, protocol.VALIDATION_SEED, args.val_episodes)
        print(f"[{data} {args.name} seed {seed}] step {step}: validation {validation[step]['success']:.2f}", flush=True)
    chosen = choose(validation)
    model.load_state_dict(snapshots[chosen])
    test = rollout(model, spec.task, protocol.TEST_SEED, args.test_episodes)
    print(f"[{data} {args.name} seed {seed}] step {chosen} chosen: test {test['success']:.2f}", flush=True)
    row = {"variant": args.name, "seed": seed, "steps": args.steps, "train_s": train_s, "chosen_step": float(chosen),
           "validation": {str(s): v for s, v in validation.items()},
           "validation_success": validation[chosen]["success"],
           "success": test["success"], "successes": test["successes"], "eval_split": "test",
           "eval_seeds": test["seeds"], "eval_s": test["eval_s"], "train_episodes": len(train_eps),
           "train_frames": len(obs), "normalize": args.normalize, "std_floor": args.std_floor, "hidden": 1024,
           "lr": args.lr, "batch_size": args.batch_size}
    if test["steps_to_goal"] is not None or spec.task.startswith("PointMaze"):
        row.update(steps_to_goal=test["steps_to_goal"], episode_lengths=test["episode_lengths"])
    write_record(path, "bc_baseline.py", data, row)
    print(f"wrote {path}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, choices=sorted(DATASETS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--name", default="bc", help="the method's name in the record (bc__seed<k>.json)")
    parser.add_argument("--steps", type=int, default=10000)
    parser.add_argument("--checkpoints", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=100)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--normalize", choices=("mean_std", "none"), default="mean_std",
                        help="standardize the inputs by the training frames' mean and std (as LeRobot's policies "
                             "do), or feed them raw (robomimic's default for low-dim BC)")
    parser.add_argument("--std-floor", type=float, default=0.0,
                        help="with --normalize mean_std: divide by max(std, this), as GRALP's state_std_floor")
    parser.add_argument("--val-episodes", type=int, default=20)
    parser.add_argument("--test-episodes", type=int, default=50)
    parser.add_argument("--data-dir", default=str(REPO / "runs" / "bench_data"))
    parser.add_argument("--results", default=str(REPO / "results"))
    args = parser.parse_args()
    git_commit()  # the code this run starts from, before anything can change it
    torch.set_num_threads(1)
    for seed in args.seeds:
        for data in args.data:
            run(args, data, seed)


if __name__ == "__main__":
    main()
