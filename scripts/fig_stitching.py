#!/usr/bin/env python
"""The stitching figure: the maze, the data's coverage, and one rollout per policy from the same start.

    python scripts/fig_stitching.py --data runs/bench_data/maze-medium \\
        --policy gralp=runs/bench/maze-medium/gralp/seed0/train/checkpoints/004000/pretrained_model \\
        --policy act=... --seed 200000 --figure docs/stitching.png

Left: the data's coverage (log count of recorded positions per 0.1 x 0.1 bin) with the walls, the fixed goal
(star) and the evaluation start cells (outlined). Right: each ``--policy NAME=CHECKPOINT`` rolled out once by
LeRobot's own ``lerobot_eval.rollout`` in the ``pointmaze`` env (the dataset's maze), seeded ``--seed`` (the
first test seed by default), so every policy starts from the same point; ``--data-policy`` adds the policy that
made the data (``scripts/maze_data_policy.py``) from that start. Prints the dataset's stitching check
(``lerobot_gralp.data.pointmaze.stitching_check``, recomputed from the recorded positions) and, per policy,
whether it reached the goal and in how many steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from lerobot_gralp import protocol  # noqa: E402
from lerobot_gralp.data.pointmaze import format_check, stitching_check  # noqa: E402
from lerobot_gralp.envs.maze import Maze, evaluation_starts, get_maze  # noqa: E402


def dataset_positions(root: Path) -> tuple[list[np.ndarray], dict]:
    """Per-episode (T, 2) positions of a ``gralp-collect pointmaze`` dataset, and its ``meta/gralp.json``."""
    import pandas as pd

    from lerobot_gralp.data.writer import read_gralp_meta

    frames = pd.concat([pd.read_parquet(p, columns=["episode_index", "frame_index", "observation.state"])
                        for p in sorted((root / "data").rglob("*.parquet"))])
    frames = frames.sort_values(["episode_index", "frame_index"])
    episodes = [np.stack(g["observation.state"].to_numpy())[:, :2] for _, g in frames.groupby("episode_index")]
    return episodes, read_gralp_meta(root)


def load_checkpoint(checkpoint: str, maze: str) -> SimpleNamespace:
    """A pretrained_model folder as lerobot-eval loads it for the ``pointmaze`` env of ``maze``: the policy (eval
    mode, CPU), its pre/post processors, the env's processors and the env config."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_policy_gralp  # noqa: F401  (registers gralp and the envs, as LeRobot's plugin discovery does)
    from lerobot_gralp.envs.pointmaze import PointMazeEnvConfig

    env_cfg = PointMazeEnvConfig(maze=maze)
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.pretrained_path, cfg.device = checkpoint, "cpu"
    policy = make_policy(cfg=cfg, env_cfg=env_cfg)
    policy.eval()
    pre, post = make_pre_post_processors(policy_cfg=cfg, pretrained_path=checkpoint,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=cfg)
    return SimpleNamespace(policy=policy, pre=pre, post=post, env_pre=env_pre, env_post=env_post, env_cfg=env_cfg)


def rollout_loaded(loaded: SimpleNamespace, env, seed: int) -> dict:
    """One ``lerobot_eval.rollout`` of a :func:`load_checkpoint` policy in ``env`` (a one-env vector env of
    ``loaded.env_cfg``) from env seed ``seed``: positions, success, steps."""
    import torch
    from lerobot.scripts.lerobot_eval import rollout

    torch.manual_seed(seed)  # the policy's own draws (CEM), so the figure is the same on every run
    with torch.no_grad():
        out = rollout(env, loaded.policy, loaded.env_pre, loaded.env_post, loaded.pre, loaded.post, seeds=[seed],
                      return_observations=True)
    done = out["done"][0].numpy()
    steps = int(np.argmax(done)) + 1 if done.any() else len(done)
    xy = out["observation"]["observation.state"][0, : steps + 1, :2].numpy()
    return {"positions": xy, "success": bool(out["success"][0, :steps].any()), "steps": steps}


def rollout_positions(checkpoint: str, maze: str, seed: int) -> dict:
    """One ``lerobot_eval.rollout`` of a checkpoint from the env seeded ``seed``: positions, success, steps."""
    loaded = load_checkpoint(checkpoint, maze)
    env = loaded.env_cfg.create_envs(1)["pointmaze"][0]
    try:
        return rollout_loaded(loaded, env, seed)
    finally:
        env.close()


def data_policy_positions(maze: Maze, meta: dict, seed: int) -> dict:
    """One episode of the policy that made the data (``scripts/maze_data_policy.py``'s ``DataPolicy``, its seed 0)
    in the env seeded ``seed``: positions, success, steps."""
    import torch
    from maze_data_policy import DataPolicy

    from lerobot_gralp.envs.pointmaze_env import PointMazeGoalEnv

    env = PointMazeGoalEnv(maze.name, render_mode=None)
    policy = DataPolicy(maze, meta["noise"], meta["max_segment"], 0)
    policy.reset(0)
    obs, _ = env.reset(seed=seed)
    xy, done, steps, info = [obs["agent_pos"][:2]], False, 0, {}
    while not done:
        batch = {"observation.state": torch.as_tensor(obs["agent_pos"])[None]}
        obs, _, terminated, truncated, info = env.step(policy(batch))
        xy.append(obs["agent_pos"][:2])
        steps, done = steps + 1, terminated or truncated
    env.close()
    return {"positions": np.stack(xy), "success": bool(info["is_success"]), "steps": steps}


def draw_maze(ax, maze: Maze, starts: list) -> None:
    from matplotlib.patches import Rectangle

    rows, cols = maze.shape
    for r in range(rows):
        for c in range(cols):
            x, y = maze.cell_to_xy((r, c)) - 0.5
            if maze.grid[r][c]:
                ax.add_patch(Rectangle((x, y), 1, 1, color="0.25", zorder=3))
            elif (r, c) in starts:
                ax.add_patch(Rectangle((x + 0.05, y + 0.05), 0.9, 0.9, fill=False, ec="tab:orange", lw=1, zorder=4))
    gx, gy = maze.goal_xy
    ax.plot(gx, gy, marker="*", ms=16, color="gold", mec="k", zorder=6)
    ax.set_xlim(-cols / 2, cols / 2)
    ax.set_ylim(-rows / 2, rows / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a gralp-collect pointmaze dataset folder")
    parser.add_argument("--policy", action="append", default=[], metavar="NAME=CHECKPOINT",
                        help="a pretrained_model folder to roll out (repeatable)")
    parser.add_argument("--data-policy", action="store_true",
                        help="also roll out the policy that made the data (scripts/maze_data_policy.py)")
    parser.add_argument("--seed", type=int, default=protocol.TEST_SEED, help="env seed of the rollouts' start")
    parser.add_argument("--figure", default=str(REPO / "docs" / "stitching.png"))
    parser.add_argument("--record", default=None, help="also write the printed numbers to this JSON file")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    episodes, meta = dataset_positions(Path(args.data))
    maze = get_maze(meta["maze"])
    check = stitching_check(maze, episodes, [[s[0] for s in e] for e in meta["segments"]])
    print(format_check(check))
    runs = {"data policy": data_policy_positions(maze, meta, args.seed)} if args.data_policy else {}
    for item in args.policy:
        name, _, path = item.partition("=")
        runs[name] = rollout_positions(path, maze.name, args.seed)
    for name in runs:
        print(f"{name}: {'reached the goal' if runs[name]['success'] else 'did not reach the goal'} in "
              f"{runs[name]['steps']} steps from seed {args.seed} (start cell "
              f"{maze.xy_to_cell(runs[name]['positions'][0])})")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    starts = evaluation_starts(maze)
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    rows, cols = maze.shape
    xy = np.concatenate(episodes)
    hist, xe, ye = np.histogram2d(xy[:, 0], xy[:, 1], bins=(cols * 10, rows * 10),
                                  range=[[-cols / 2, cols / 2], [-rows / 2, rows / 2]])
    axes[0].imshow(np.log1p(hist.T), origin="lower", extent=(xe[0], xe[-1], ye[0], ye[-1]), cmap="Blues")
    draw_maze(axes[0], maze, starts)
    axes[0].set_title(f"data: {len(episodes)} episodes, {check['segments']} segments of <= "
                      f"{check['longest_reach']} moves", fontsize=9)
    draw_maze(axes[1], maze, starts)
    for (name, run), color in zip(runs.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False):
        p = run["positions"]
        label = f"{name}: {'goal' if run['success'] else 'no goal'} in {run['steps']} steps"
        axes[1].plot(p[:, 0], p[:, 1], color=color, lw=1.5, label=label, zorder=5)
        axes[1].plot(p[0, 0], p[0, 1], "o", color=color, zorder=5)
    if runs:
        axes[1].legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), fontsize=8, ncol=2)
    axes[1].set_title(f"one rollout per policy from env seed {args.seed}", fontsize=9)
    fig.suptitle(f"PointMaze {maze.name}: goal (star), evaluation starts (orange), at least "
                 f"{check['nearest_start']} moves from it", fontsize=10)
    fig.tight_layout()
    Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=110)
    print(f"wrote {args.figure}")
    if args.record:
        record = {"command": "scripts/fig_stitching.py " + " ".join(sys.argv[1:]), "stitching_check": check,
                  "rollouts": {k: {"success": v["success"], "steps": v["steps"]} for k, v in runs.items()}}
        Path(args.record).write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
