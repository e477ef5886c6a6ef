#!/usr/bin/env python
"""Reference rows of the stitching table: the policy that made the data, and the goal-directed controller.

    python scripts/maze_data_policy.py --data maze-medium --seeds 0 1 2

On the test episodes of ``--env.type=pointmaze`` (env seeds 200000 + i, the evaluation starts):

* ``data_policy``: what generated ``gralp-collect pointmaze`` data (the waypoint controller to random goal cells at
  most ``max_segment`` moves away, action noise as recorded in the dataset's ``meta/gralp.json``), i.e. what a
  perfect imitation of the data would do. ``--seeds`` seed its goal draws and noise (seed k: episode i draws from
  ``default_rng([k, i])``), the analogue of training seeds.
* ``goal_controller``: the same controller sent straight to the fixed goal, without noise (an upper bound: the
  shortest path, as the data never shows it from these starts).

Each (row, seed) is written to ``results/bench_<data>/<row>__seed<k>.json`` in the row format of
``scripts/results_table.py``, with the per-episode successes and lengths and the mean steps to the goal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO))

from benchmark_tasks import DATASETS, build_data, write_record  # noqa: E402
from sweep import git_commit, roll_out  # noqa: E402

from lerobot_gralp import protocol  # noqa: E402
from lerobot_gralp.data.pointmaze import next_goal_cell  # noqa: E402
from lerobot_gralp.data.writer import read_gralp_meta  # noqa: E402
from lerobot_gralp.envs.maze import WaypointController, get_maze  # noqa: E402
from lerobot_gralp.envs.pointmaze_env import GOAL_RADIUS  # noqa: E402


class DataPolicy:
    """The collector's behaviour as a policy: random goal cells near the point, PD to each, Gaussian noise."""

    def __init__(self, maze, noise: float, max_segment: int, seed: int):
        self.maze, self.noise, self.max_segment, self.seed = maze, noise, max_segment, seed
        self.controller = WaypointController(maze)

    def reset(self, episode: int) -> None:
        self.rng, self.goal = np.random.default_rng([self.seed, episode]), None

    def __call__(self, batch: dict) -> np.ndarray:
        state = batch["observation.state"][0].numpy().astype(np.float64)
        position = state[:2]
        if self.goal is None or np.linalg.norm(position - self.maze.cell_to_xy(self.goal)) <= GOAL_RADIUS:
            self.goal = next_goal_cell(self.maze, self.rng, position, self.max_segment)
        action = self.controller(position, state[2:], self.goal, self.maze.cell_to_xy(self.goal))
        return np.clip(action + self.noise * self.rng.standard_normal(2), -1.0, 1.0).astype(np.float32)


def run(args, data: str, name: str, seed: int) -> None:
    spec = DATASETS[data]
    path = Path(args.results) / f"bench_{data}" / f"{name}__seed{seed}.json"
    if path.exists():
        print(f"{path} exists: skipped")
        return
    meta = read_gralp_meta(build_data(args, data))
    maze = get_maze(meta["maze"])
    if name == "data_policy":
        policy = DataPolicy(maze, meta["noise"], meta["max_segment"], seed)
        act, on_reset = policy, policy.reset
    else:
        controller = WaypointController(maze)

        def act(batch):
            s = batch["observation.state"][0].numpy().astype(np.float64)
            return controller(s[:2], s[2:], maze.goal_cell, maze.goal_xy).astype(np.float32)

        on_reset = None
    successes, lengths, seconds = roll_out(spec.task, protocol.TEST_SEED, args.test_episodes, act, on_reset)
    reached = [n for n, ok in zip(lengths, successes, strict=True) if ok]
    row = {"variant": name, "seed": seed, "success": float(np.mean(successes)),
           "successes": [int(s) for s in successes], "episode_lengths": lengths,
           "steps_to_goal": float(np.mean(reached)) if reached else None, "eval_split": "test",
           "eval_seeds": [protocol.TEST_SEED, protocol.TEST_SEED + args.test_episodes - 1], "eval_s": seconds}
    print(f"[{data} {name} seed {seed}] test success {row['success']:.2f}, steps to goal {row['steps_to_goal']}")
    write_record(path, "maze_data_policy.py", data, row)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="maze-medium", choices=[d for d, s in DATASETS.items()
                                                                  if s.collector == "pointmaze"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--test-episodes", type=int, default=50)
    parser.add_argument("--data-dir", default=str(REPO / "runs" / "bench_data"))
    parser.add_argument("--results", default=str(REPO / "results"))
    args = parser.parse_args()
    git_commit()  # the code this run starts from, before anything can change it
    for seed in args.seeds:
        run(args, args.data, "data_policy", seed)
    run(args, args.data, "goal_controller", 0)  # deterministic: one seed


if __name__ == "__main__":
    main()
