"""PointMaze with ONE fixed goal, as D4RL's maze2d: the eval env of ``--env.type=pointmaze`` and the collector's env.

Wraps gymnasium-robotics ``PointMaze_{UMaze,Medium,Large}-v3`` (a force-driven point, 100 Hz, velocity
clipped to 5) and differs from it where maze2d's evaluation does:

* **Goal**: fixed at the centre of the maze's evaluation goal cell (:data:`lerobot_gralp.envs.maze.MAZES`), not
  drawn per episode, and never moved.
* **Starts**: drawn with the env's seeded ``np_random`` from :func:`~lerobot_gralp.envs.maze.evaluation_starts`
  (cells farther from the goal than any goal-to-goal segment of the collector's data), plus gymnasium-robotics'
  uniform +-0.25 position noise; ``reset(options={"start_cell": (row, col)})`` picks the cell instead.
* **Reward and success**: reward 1 when the point is within :data:`GOAL_RADIUS` (0.5) of the goal, else 0;
  ``info["is_success"]`` the same test. With ``terminate_on_success`` (evaluation) the episode terminates there;
  without it (the collector's continuing task) nothing ever terminates. Episodes are truncated after
  ``episode_length`` steps.

Observation (the layout of :func:`lerobot_gralp.data.layout.pointmaze_layout`, the same as ``gralp-convert minari``
writes for a PointMaze Minari dataset): ``agent_pos`` = gymnasium-robotics' ``observation`` (x, y, vx, vy) ->
``observation.state``; ``environment_state`` = ``achieved_goal`` (x, y) + ``desired_goal`` (the fixed goal) ->
``observation.environment_state``. Action: the force (2,) in [-1, 1]. ``render()``: an rgb frame of the maze.

Gymnasium ids ``gralp/PointMaze_{UMaze,Medium,Large}-v0`` (``gym.make("gralp/PointMaze_Medium-v0")``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..data.layout import ENV_AGENT_POS, ENV_ENVIRONMENT_STATE, POINTMAZE_ACTION_DIM, pointmaze_observation
from .d4rl_envs import _check_render_mode, _GymnasiumRoboticsWrapper, _make_gymnasium_robotics_env
from .maze import Cell, evaluation_starts, get_maze, task_text

#: the point has reached the goal within this distance (D4RL maze2d's 0.5)
GOAL_RADIUS = 0.5
#: gymnasium-robotics' uniform position noise on a reset cell's centre, in cells
POSITION_NOISE = 0.25
FPS = 100  # MuJoCo timestep 0.01 s, frame_skip 1
GYM_IDS = {"umaze": "gralp/PointMaze_UMaze-v0", "medium": "gralp/PointMaze_Medium-v0",
           "large": "gralp/PointMaze_Large-v0"}


class PointMazeGoalEnv(_GymnasiumRoboticsWrapper):
    """PointMaze with a fixed goal (see the module docstring); rendering and closing are the D4RL envs'."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, maze: str = "medium", episode_length: int | None = None, terminate_on_success: bool = True,
                 start_cells: list[Cell] | None = None, render_mode: str | None = "rgb_array", width: int = 256,
                 height: int = 256):
        _check_render_mode(render_mode)
        self.maze = get_maze(maze)
        self.episode_length = int(episode_length or self.maze.episode_length)
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        self._max_episode_steps = self.episode_length  # what lerobot-eval reads for its rollout length
        self.terminate_on_success = terminate_on_success
        self.start_cells = [tuple(c) for c in (start_cells or evaluation_starts(self.maze))]
        for cell in self.start_cells:
            if not self.maze.is_free(cell):
                raise ValueError(f"{maze} maze: start cell {cell} is a wall or outside the maze")
        self.render_mode = render_mode
        self.task = maze  # lerobot-eval reads task / task_description (the dataset's task string)
        self.task_description = task_text(maze)
        self._inner = _make_gymnasium_robotics_env(self.maze.gym_id, continuing_task=True, reset_target=False,
                                                   render_mode=render_mode, width=width, height=height)
        self.observation_space = spaces.Dict({
            ENV_AGENT_POS: spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32),
            ENV_ENVIRONMENT_STATE: spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(POINTMAZE_ACTION_DIM,), dtype=np.float32)
        self.goal = self.maze.goal_xy
        self._steps = 0

    @property
    def sim(self) -> Any:
        """The wrapped gymnasium-robotics ``PointMazeEnv``."""
        return self._inner

    def _observe(self, raw: dict) -> tuple[dict[str, np.ndarray], float, bool]:
        raw = dict(raw, desired_goal=self.goal)
        state, env_state = pointmaze_observation(raw)
        reached = bool(np.linalg.norm(raw["achieved_goal"] - self.goal) <= GOAL_RADIUS)
        return {ENV_AGENT_POS: state, ENV_ENVIRONMENT_STATE: env_state}, float(reached), reached

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cell = (options or {}).get("start_cell")
        if cell is None:
            cell = self.start_cells[int(self.np_random.integers(len(self.start_cells)))]
        cell = tuple(int(v) for v in cell)
        if not self.maze.is_free(cell):
            raise ValueError(f"{self.maze.name} maze: start cell {cell} is a wall or outside the maze")
        raw, _ = self._inner.reset(seed=seed, options={"goal_cell": np.array(self.maze.goal_cell),
                                                       "reset_cell": np.array(cell)})
        self._inner.goal = self.goal.copy()  # gymnasium-robotics added noise to it: the goal is fixed here
        self._inner.update_target_site_pos()
        self._steps = 0
        obs, _, reached = self._observe(raw)
        return obs, {"is_success": reached}

    def step(self, action):
        raw, _, _, _, _ = self._inner.step(np.asarray(action, dtype=np.float64))
        self._steps += 1
        obs, reward, reached = self._observe(raw)
        terminated = reached and self.terminate_on_success
        truncated = (not terminated) and self._steps >= self.episode_length
        return obs, reward, terminated, truncated, {"is_success": reached}


class GoalDictObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """gymnasium-robotics' own observation dict (``observation``, ``achieved_goal``, ``desired_goal``) of a
    :class:`PointMazeGoalEnv`: what a PointMaze Minari dataset records (the collector's ``--minari-dataset-id``)."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        box = lambda n: spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box(4), "achieved_goal": box(2), "desired_goal": box(2)})

    def observation(self, observation):
        env_state = observation[ENV_ENVIRONMENT_STATE]
        return {"observation": observation[ENV_AGENT_POS].copy(), "achieved_goal": env_state[:2].copy(),
                "desired_goal": env_state[2:].copy()}


def register_envs() -> None:
    for maze, gym_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=f"{__name__}:PointMazeGoalEnv", kwargs={"maze": maze},
                         max_episode_steps=None)
