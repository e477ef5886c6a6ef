#!/usr/bin/env python
"""Where a PointMaze GRALP checkpoint fails, and what its critic prefers there.

    python scripts/maze_failures.py --checkpoint runs/models/maze_medium/base/seed0 --split validation \\
        --probe 1.4,1.1 --probe 0.9,-1.9 --record results/diag_maze_medium/base__seed0.json

1. Rolls the checkpoint out on ``--episodes`` episodes of ``--env.type=pointmaze`` (``--split``: validation or
   test env seeds, as ``scripts/sweep.py``; each episode by LeRobot's ``lerobot_eval.rollout``, torch seeded with
   the env seed, so the successes are the sweep's) and prints, per start cell, how many episodes reached the
   goal, and how many failures spent most of their steps in each cell (where they are trapped); the record also
   has each failure's start, steps in that cell and last position.
2. At each ``--probe X,Y`` position (zero velocity; e.g. where a failure ended), prints V(s), the direction the
   shortest path to the goal leaves that cell by, the mean force of the chunk a freshly reset policy acts with
   there (planner -> CEM -> DDIM with no planner context and no previous skill, torch seeded as the first
   rollout; in env units, before the env's clip to [-1, 1]), and, over ``--latents`` skills drawn from the CDAE's
   state prior p(z|s) and decoded, min(Q1, Q2) grouped by the direction of each decoded chunk's mean force
   (right, up, left, down; mean and max), and V at the cell centres (zero velocity) along the shortest path from
   that cell to the goal. CEM searches around the planner's Gaussian for the latent of highest min(Q1, Q2), so a
   critic that ranks pushing into a wall above the way out may trap it there; the prior's draws only show how the
   critic ranks the skills the data has at that state. Zero velocity is what a point pressed against a wall has,
   not what the data has mid-corridor, so V at the centres of cells the data crosses at speed is a probe off the
   data, not its values.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from lerobot_gralp import protocol  # noqa: E402
from lerobot_gralp.envs.maze import Maze, get_maze  # noqa: E402

DIRECTIONS = {(0, 1): "right", (-1, 0): "up", (0, -1): "left", (1, 0): "down"}  # cell (row, col) steps


def direction_names(actions) -> list[str]:
    """right / up / left / down of each (x, y) mean action (angle bins of 90 degrees centred on the axes)."""
    angle = np.degrees(np.arctan2(actions[:, 1], actions[:, 0]))
    return [("right", "up", "left", "down")[int(((a + 45) % 360) // 90)] for a in angle]


def way_out(maze: Maze, cell) -> str:
    """The direction a shortest path from ``cell`` to the goal leaves it by (``"at the goal"`` there)."""
    path = maze.path(tuple(cell), maze.goal_cell)
    return DIRECTIONS[(path[1][0] - path[0][0], path[1][1] - path[0][1])] if len(path) > 1 else "at the goal"


def failures(maze: Maze, loaded, first: int, episodes: int) -> dict:
    from fig_stitching import rollout_loaded

    per_start, failed = collections.defaultdict(lambda: [0, 0]), []
    env = loaded.env_cfg.create_envs(1)["pointmaze"][0]
    for seed in range(first, first + episodes):
        run = rollout_loaded(loaded, env, seed)
        cells = [maze.xy_to_cell(p) for p in run["positions"]]  # the reset observation, then one per step
        per_start[cells[0]][0] += int(run["success"])
        per_start[cells[0]][1] += 1
        if not run["success"]:
            trap, steps = collections.Counter(cells[1:]).most_common(1)[0]
            failed.append({"seed": seed, "start": list(cells[0]), "trapped_in": list(trap), "steps_there": steps,
                           "last_position": [round(float(v), 3) for v in run["positions"][-1]]})
    env.close()
    return {"per_start": {f"{r},{c}": v for (r, c), v in sorted(per_start.items())}, "failures": failed}


def probe(maze: Maze, loaded, points: list, latents: int, seed: int) -> dict:
    import torch

    policy, pre, post = loaded.policy, loaded.pre, loaded.post
    goal = torch.as_tensor(maze.goal_xy, dtype=torch.float32)

    def at_rest(xy: torch.Tensor) -> dict:  # (N, 2) positions, zero velocity -> the normalized policy batch
        return pre({"observation.state": torch.cat([xy, torch.zeros_like(xy)], 1),
                    "observation.environment_state": torch.cat([xy, goal.expand_as(xy)], 1)})

    force = lambda chunk: post(chunk.reshape(-1, chunk.shape[-1])).reshape(chunk.shape)  # env units
    out = {}
    for point in points:
        cell = maze.xy_to_cell(point)
        batch = at_rest(torch.as_tensor([point], dtype=torch.float32))
        torch.manual_seed(seed)
        policy.reset()
        with torch.no_grad():
            acted = force(policy.predict_action_chunk(batch))[0].mean(0).numpy()
            state = policy.acting_state(batch).expand(latents, -1)
            z = policy.cdae.prior(state).sample()
            chunk = force(policy.cdae.decode(state, z))  # (N, H, 2)
            q = policy.critic.q_min(state, z).numpy()
            v = float(policy.critic.v(state[:1]).item())
            centres = np.stack([maze.cell_to_xy(c) for c in maze.path(cell, maze.goal_cell)])
            on_path = at_rest(torch.as_tensor(centres, dtype=torch.float32))
            v_path = policy.critic.v(policy.acting_state(on_path)).squeeze(-1).tolist()
        names = np.array(direction_names(chunk.mean(1).numpy()))
        out[f"{point[0]:g},{point[1]:g}"] = {
            "cell": list(cell), "v": v, "shortest_path_leaves": way_out(maze, cell),
            "v_along_shortest_path": [round(x, 3) for x in v_path],
            "acted_force": [round(float(f), 3) for f in acted], "acted_direction": direction_names(acted[None])[0],
            "q_by_direction": {d: {"n": int((names == d).sum()), "mean": float(q[names == d].mean()),
                                   "max": float(q[names == d].max())}
                               for d in ("right", "up", "left", "down") if (names == d).any()}}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a GRALP pretrained_model folder")
    parser.add_argument("--maze", default="medium")
    parser.add_argument("--split", choices=["validation", "test"], default="validation")
    parser.add_argument("--episodes", type=int, default=50, help="rollouts (0: only the critic probe)")
    parser.add_argument("--probe", action="append", default=[], metavar="X,Y", help="a position (repeatable)")
    parser.add_argument("--latents", type=int, default=512, help="prior draws per probed cell")
    parser.add_argument("--record", default=None, help="also write the printed numbers to this JSON file")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    maze = get_maze(args.maze)
    points = [tuple(float(v) for v in item.split(",")) for item in args.probe]
    for point, item in zip(points, args.probe, strict=True):
        if len(point) != 2 or not maze.is_free(maze.xy_to_cell(point)):
            parser.error(f"--probe {item}: not an x,y position in a free cell of the {maze.name} maze")

    from fig_stitching import load_checkpoint
    from sweep import git_commit

    loaded = load_checkpoint(args.checkpoint, maze.name)  # once: every rollout and the probe use it
    record = {"command": "scripts/maze_failures.py " + " ".join(sys.argv[1:]), "git": git_commit(),
              "split": args.split}
    if args.episodes > 0:
        record.update(failures(maze, loaded, protocol.first_seed(args.split), args.episodes))
        reached = sum(s for s, _ in record["per_start"].values())
        print(f"reached the goal in {reached} of {args.episodes} {args.split} episodes; per start cell "
              "(reached / episodes):")
        print("  " + ", ".join(f"({k}) {s}/{n}" for k, (s, n) in record["per_start"].items()))
        traps = collections.Counter(tuple(f["trapped_in"]) for f in record["failures"])
        for trap, n in traps.most_common():
            print(f"  {n} failure(s) spent most of their steps in cell {trap}")
    if points:
        record["probe"] = probe(maze, loaded, points, args.latents, protocol.first_seed(args.split))
        for point, p in record["probe"].items():
            groups = ", ".join(f"{d} {g['mean']:.2f} / {g['max']:.2f} (n={g['n']})"
                               for d, g in p["q_by_direction"].items())
            print(f"({point}) in cell {tuple(p['cell'])}: V {p['v']:.2f}; the shortest path leaves "
                  f"{p['shortest_path_leaves']}; the policy pushes {p['acted_direction']} "
                  f"{tuple(p['acted_force'])}; min Q by decoded direction, mean / max: {groups}")
            print(f"  V at the cell centres along the shortest path to the goal: "
                  f"{' '.join(f'{x:.2f}' for x in p['v_along_shortest_path'])}")
    if args.record:
        Path(args.record).parent.mkdir(parents=True, exist_ok=True)
        Path(args.record).write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
