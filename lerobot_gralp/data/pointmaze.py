"""``gralp-collect pointmaze``: random-goal PointMaze data that never goes from an evaluation start to the goal.

    gralp-collect pointmaze --maze medium --episodes 100 --steps-per-episode 1000 --seed 0 \\
        --root OUT --repo-id local/pointmaze-medium [--noise 0.3] [--max-segment K] \\
        [--minari-dataset-id gralp/pointmaze-medium/random-goals-v0 --minari-root DIR]

Built as D4RL's maze2d data were (``scripts/generation/generate_maze2d_datasets.py``): a waypoint controller
(:class:`lerobot_gralp.envs.maze.WaypointController`: shortest path over the cell grid, PD on the point) drives
gymnasium-robotics ``PointMaze_*-v3`` to a random goal cell, and on reaching it (within 0.5 of the cell's
centre) switches to a new random goal cell. Gaussian noise (``--noise``, std) is added to every action, which
is then clipped to [-1, 1]. Unlike maze2d, each new goal is drawn uniformly among the cells at most
``--max-segment`` cell moves from the point's cell (default: the maze's ``max_segment``, medium 4), so no
goal-to-goal segment joins an evaluation start of the ``pointmaze`` env to its goal: reaching the goal from
there needs several segments stitched together.

Each episode starts at a uniformly drawn free cell (+-0.25 position noise; episode ``i`` is seeded
``seed + i``) and runs ``--steps-per-episode`` steps: the data is one continuing task cut into episodes, so
``next.done`` is False everywhere (time-outs, not terminals). The env is the eval env
(:class:`lerobot_gralp.envs.pointmaze_env.PointMazeGoalEnv` without termination), so the layout
(:func:`lerobot_gralp.data.layout.pointmaze_layout`) and the reward are the eval env's: ``next.reward`` 1 on
frames within 0.5 of the maze's ONE fixed evaluation goal (the reward's goal is fixed, the data's goals are
random), ``next.success`` the same flag. fps 100.

``meta/gralp.json`` records the maze, the noise, the seeds and every segment (episode, first frame, goal
cell), from which :func:`stitching_check` re-measures, from the recorded positions, the longest segment and
compares it with the evaluation starts' distance to the goal; the command prints the check.

``--minari-dataset-id ID`` also writes the same rollouts as a Minari dataset under ``--minari-root``
(default: ``<root>-minari``), the input of ``gralp-convert minari``, which gives back these frames exactly:
observations in gymnasium-robotics' own dict (``observation``, ``achieved_goal``, ``desired_goal``; T + 1 per
episode), the env spec of ``gralp/PointMaze_<Maze>-v0``, ``infos["success"]`` with the reset's flag first, the
last step truncated. ``minari.DataCollector`` cannot record here (its episode buffer needs ``jax``, Minari's
``create`` extra, which this project does not install), so the collector fills Minari's ``EpisodeBuffer`` s
itself and writes them with ``minari.create_dataset_from_buffers``, the writer Minari provides for that.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..envs.maze import MAZES, Maze, WaypointController, evaluation_starts, get_maze, task_text
from ..envs.pointmaze_env import GOAL_RADIUS
from .layout import ACTION, OBS_ENV_STATE, OBS_STATE, pointmaze_layout
from .writer import (
    DataError,
    DatasetSummary,
    Episode,
    TargetExistsError,
    check_target,
    reward_done_success,
    write_lerobot_dataset,
)

SOURCE = "gralp-collect pointmaze"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--maze", required=True, choices=list(MAZES), help="gymnasium-robotics PointMaze map")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes to write")
    parser.add_argument("--steps-per-episode", type=int, default=1000, metavar="T",
                        help="steps per episode (default 1000); episodes end in a time-out")
    parser.add_argument("--seed", type=int, default=0, help="seed of episode 0 (episode i: seed + i)")
    parser.add_argument("--noise", type=float, default=0.3, metavar="STD",
                        help="std of the Gaussian noise on every action, before clipping to [-1, 1] (default 0.3)")
    parser.add_argument("--max-segment", type=int, default=None, metavar="K",
                        help="each new goal cell is at most K cell moves from the point's cell (default: the maze's, "
                             f"{', '.join(f'{m.name} {m.max_segment}' for m in MAZES.values())})")
    parser.add_argument("--minari-dataset-id", default=None, metavar="ID",
                        help="also write the rollouts as this Minari dataset (Minari's own writer)")
    parser.add_argument("--minari-root", default=None, metavar="DIR",
                        help="folder of the Minari dataset (its MINARI_DATASETS_PATH; default <root>-minari)")


def segment_lengths(maze: Maze, positions: np.ndarray, starts: list[int]) -> tuple[list[int], list[int]]:
    """Per segment (``starts``: first frames, ascending, of one episode's segments): (cell moves from the
    segment's first cell to its last cell, the most cell moves from its first cell to any cell it visits). A
    segment runs from its first frame to the next segment's first frame, where its goal was reached, included
    (the last one to the episode's last frame)."""
    ends = [*starts[1:], len(positions) - 1]
    to_end, farthest = [], []
    for a, b in zip(starts, ends, strict=True):
        cells = [maze.xy_to_cell(p) for p in positions[a : b + 1]]
        dist = maze.distances(cells[0]) if maze.is_free(cells[0]) else {}
        far = [dist.get(c, -1) for c in cells if maze.is_free(c)]
        to_end.append(dist.get(cells[-1], -1))
        farthest.append(max(far, default=0))
    return to_end, farthest


def stitching_check(maze: Maze, episode_positions: list[np.ndarray], episode_segments: list[list[int]]) -> dict:
    """Whether every evaluation start is farther from the goal than any segment of the data reaches.

    ``episode_positions[e]``: (T, 2) recorded positions of episode ``e``; ``episode_segments[e]``: the first
    frames of its segments. A segment's reach is the most cell moves from its first cell to any cell it visits
    (at least its goal-to-goal length). Returns the longest reach and goal-to-goal length, each evaluation
    start's distance to the goal, and ``ok`` (every start farther than the longest reach).
    """
    reach, length = 0, 0
    for positions, starts in zip(episode_positions, episode_segments, strict=True):
        to_end, farthest = segment_lengths(maze, np.asarray(positions), list(starts))
        reach, length = max(reach, *farthest), max(length, *to_end)
    to_goal = maze.distances(maze.goal_cell)
    starts = {str(c): to_goal[c] for c in evaluation_starts(maze)}
    nearest = min(starts.values())
    return {"maze": maze.name, "segments": int(sum(len(s) for s in episode_segments)),
            "longest_segment": int(length), "longest_reach": int(reach), "evaluation_starts": starts,
            "nearest_start": int(nearest), "ok": bool(nearest > reach)}


def format_check(check: dict) -> str:
    verdict = "holds" if check["ok"] else "FAILS"
    return (f"stitching check {verdict} ({check['maze']}): {check['segments']} segments, the longest joins cells "
            f"{check['longest_segment']} moves apart and reaches {check['longest_reach']} moves from its first "
            f"cell; the {len(check['evaluation_starts'])} evaluation starts are {check['nearest_start']}-"
            f"{max(check['evaluation_starts'].values())} moves from the goal")


def next_goal_cell(maze: Maze, rng: np.random.Generator, position: np.ndarray, max_segment: int) -> tuple[int, int]:
    """A goal cell drawn uniformly among those 1 to ``max_segment`` moves from the point's cell."""
    cell = maze.xy_to_cell(position)
    if not maze.is_free(cell):  # on a wall's edge: measure from the nearest free cell
        cell = min(maze.free_cells, key=lambda c: np.linalg.norm(maze.cell_to_xy(c) - position))
    near = sorted(c for c, d in maze.distances(cell).items() if 1 <= d <= max_segment)
    return near[int(rng.integers(len(near)))]


class _Collector:
    """Drives the waypoint controller through random goal cells (see the module docstring)."""

    def __init__(self, env, maze: Maze, *, noise: float, max_segment: int):
        self.env, self.maze, self.noise, self.max_segment = env, maze, noise, max_segment
        self.controller = WaypointController(maze)

    def episode(self, seed: int, steps: int) -> tuple[dict[str, np.ndarray], list[list[int]], tuple]:
        """One episode's frames, its segments ([first frame, goal row, goal col] each) and the observation after
        its last step ((state, environment_state))."""
        rng = np.random.default_rng(seed)
        obs, _ = self.env.reset(seed=seed, options={"start_cell": self.maze.free_cells[
            int(rng.integers(len(self.maze.free_cells)))]})
        goal = next_goal_cell(self.maze, rng, obs["agent_pos"][:2], self.max_segment)
        segments = [[0, *goal]]
        states, env_states, actions, rewards = [], [], [], []
        for t in range(steps):
            state = obs["agent_pos"]
            action = self.controller(state[:2], state[2:], goal, self.maze.cell_to_xy(goal))
            action = np.clip(action + self.noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
            states.append(state)
            env_states.append(obs["environment_state"])
            actions.append(action)
            obs, reward, terminated, _, _ = self.env.step(action)
            rewards.append(reward)
            if terminated:
                raise RuntimeError("the collector's env must not terminate")
            position = obs["agent_pos"][:2]
            if t + 1 < steps and np.linalg.norm(position - self.maze.cell_to_xy(goal)) <= GOAL_RADIUS:
                goal = next_goal_cell(self.maze, rng, position, self.max_segment)
                segments.append([t + 1, *goal])
        rewards = np.asarray(rewards, dtype=np.float32)
        frames = {OBS_STATE: np.stack(states), OBS_ENV_STATE: np.stack(env_states), ACTION: np.stack(actions),
                  **reward_done_success(rewards, False, rewards > 0)}
        return frames, segments, (obs["agent_pos"], obs["environment_state"])


def minari_buffer(index: int, seed: int, frames: dict[str, np.ndarray], last: tuple):
    """Minari's ``EpisodeBuffer`` of one collected episode: what ``minari.DataCollector`` records from
    :class:`~lerobot_gralp.envs.pointmaze_env.GoalDictObservation` (T + 1 observations, the reset's info first)."""
    from minari.data_collector import EpisodeBuffer

    state = np.concatenate([frames[OBS_STATE], last[0][None]])
    env_state = np.concatenate([frames[OBS_ENV_STATE], last[1][None]])
    rewards = frames["next.reward"].reshape(-1)
    success = np.concatenate([[bool(np.linalg.norm(env_state[0, :2] - env_state[0, 2:]) <= GOAL_RADIUS)], rewards > 0])
    n = len(rewards)
    return EpisodeBuffer(id=index, seed=seed, observations={"observation": state, "achieved_goal": env_state[:, :2],
                                                            "desired_goal": env_state[:, 2:]},
                         actions=frames[ACTION], rewards=rewards.astype(np.float64).tolist(),
                         terminations=[False] * n, truncations=[False] * (n - 1) + [True], infos={"success": success})


def _minari_target(args) -> tuple[Path, Path]:
    """(MINARI_DATASETS_PATH, the dataset folder) of ``--minari-dataset-id``; refuses an existing dataset."""
    from minari.dataset.minari_dataset import DATASET_ID_RE

    dataset_id = args.minari_dataset_id
    # minari's own pattern, with the version it leaves optional required (its parser fails on a missing -vN
    # with a TypeError, not with the ValueError of a malformed id)
    match = DATASET_ID_RE.fullmatch(dataset_id)
    if match is None or match.group("version") is None:
        raise DataError(f"--minari-dataset-id {dataset_id!r} is not a Minari dataset id ([namespace/]name-vN)")
    root = Path(args.minari_root or f"{os.path.abspath(args.root)}-minari")
    folder = root / args.minari_dataset_id
    if folder.exists():
        raise TargetExistsError(f"Minari dataset '{folder}' already exists; remove it or choose another "
                                "--minari-dataset-id / --minari-root")
    return root, folder


def run(args: argparse.Namespace) -> DatasetSummary:
    import gymnasium as gym

    from ..envs.pointmaze_env import FPS, GYM_IDS, GoalDictObservation, register_envs

    maze = get_maze(args.maze)
    for name, value, low in (("--episodes", args.episodes, 1), ("--steps-per-episode", args.steps_per_episode, 2),
                             ("--max-segment", args.max_segment, 1)):
        if value is not None and value < low:
            raise DataError(f"{name} must be >= {low}, got {value}")
    if args.noise < 0:
        raise DataError(f"--noise must be >= 0, got {args.noise}")
    max_segment = args.max_segment or maze.max_segment
    check_target(args.root, args.overwrite)
    minari_root = minari_folder = None
    if args.minari_dataset_id:
        minari_root, minari_folder = _minari_target(args)

    register_envs()
    env = gym.make(GYM_IDS[maze.name], episode_length=args.steps_per_episode, terminate_on_success=False,
                   start_cells=[list(c) for c in maze.free_cells], render_mode=None, disable_env_checker=True)
    collector = _Collector(env, maze, noise=args.noise, max_segment=max_segment)
    buffers = []
    meta = {"source": SOURCE, "env": "pointmaze", "maze": maze.name, "gym_id": maze.gym_id,
            "goal_cell": list(maze.goal_cell), "goal_xy": maze.goal_xy.tolist(), "noise": args.noise,
            "max_segment": max_segment, "steps_per_episode": args.steps_per_episode,
            "seeds": [args.seed + i for i in range(args.episodes)], "segments": [],
            "minari_dataset": str(minari_folder) if minari_folder else None}
    positions = []
    start = time.perf_counter()

    def episodes() -> Iterator[Episode]:
        for i in range(args.episodes):
            frames, segments, last = collector.episode(args.seed + i, args.steps_per_episode)
            meta["segments"].append(segments)
            if minari_folder is not None:
                buffers.append(minari_buffer(i, args.seed + i, frames, last))
            positions.append(frames[OBS_STATE][:, :2])
            yield Episode(frames=frames, task=task_text(maze.name), source_id=f"seed {args.seed + i}")
        meta["stitching_check"] = stitching_check(maze, positions, [[s[0] for s in e] for e in meta["segments"]])
        meta["seconds"] = time.perf_counter() - start
        if buffers:  # written before the LeRobot dataset is moved into place
            _write_minari(buffers, GoalDictObservation(env), args.minari_dataset_id, minari_root, maze, args)

    try:
        summary = write_lerobot_dataset(episodes(), repo_id=args.repo_id, root=args.root, fps=FPS,
                                        layout=pointmaze_layout(), overwrite=args.overwrite, robot_type="point",
                                        gralp_meta=meta, total=args.episodes, desc=f"collect pointmaze {maze.name}")
    finally:
        env.close()
    steps = args.episodes * args.steps_per_episode
    print(f"pointmaze {maze.name}: {steps} steps, {sum(len(s) for s in meta['segments'])} segments, "
          f"{steps / meta['seconds']:.0f} steps/s" + (f"; Minari dataset at {minari_folder}" if minari_folder else ""))
    print(format_check(meta["stitching_check"]))
    if not meta["stitching_check"]["ok"]:
        print(f"gralp-collect: warning: some segment reaches as far as the nearest evaluation start of the pointmaze "
              f"env is from its goal (--max-segment {max_segment}; the env's starts assume {maze.max_segment}): this "
              "data does not test stitching", file=sys.stderr)
    summary.extra.update(stitching_check=meta["stitching_check"], minari_dataset=minari_folder)
    return summary


def _write_minari(buffers: list, env, dataset_id: str, root: Path, maze: Maze, args) -> None:
    from unittest import mock

    import minari

    from ..envs.pointmaze_env import GYM_IDS

    with mock.patch.dict(os.environ, {"MINARI_DATASETS_PATH": str(root)}):
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id, env=env, buffer=buffers, eval_env=GYM_IDS[maze.name], author="lerobot-gralp",
            author_email="n/a", code_permalink="lerobot_gralp/data/pointmaze.py",
            algorithm_name=f"{SOURCE} (waypoint controller, random goal cells)",
            description=f"PointMaze {maze.name}, random goal cells at most {args.max_segment or maze.max_segment} "
                        f"moves apart, action noise {args.noise}, seed {args.seed}; reward: within 0.5 of the fixed "
                        f"goal {list(maze.goal_cell)}")
