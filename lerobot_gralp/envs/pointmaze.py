"""``--env.type=pointmaze``: the stitching test, PointMaze with ONE fixed goal, for ``lerobot-eval``.

Example::

    lerobot-eval --policy.path=CKPT --env.type=pointmaze --env.maze=medium --eval.n_episodes=50 \\
        --eval.batch_size=10 --seed=200000

Light to import: the simulator is loaded in :meth:`PointMazeEnvConfig.create_envs`. The envs are
:class:`lerobot_gralp.envs.pointmaze_env.PointMazeGoalEnv`: the maze's fixed goal, starts drawn (seeded by
``lerobot-eval``'s ``--seed`` + episode index) from the evaluation start cells, success and termination within
0.5 of the goal. Their ``agent_pos`` (x, y, vx, vy) and ``environment_state`` (x, y, goal x, goal y) map to
``observation.state`` and ``observation.environment_state``: the layout ``gralp-collect pointmaze`` and
``gralp-convert minari`` write.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from ..data.layout import ENV_AGENT_POS, ENV_ENVIRONMENT_STATE, pointmaze_layout
from .maze import get_maze


@EnvConfig.register_subclass("pointmaze")
@dataclass
class PointMazeEnvConfig(EnvConfig):
    """PointMaze with a fixed goal.

    maze: ``umaze``, ``medium`` or ``large`` (gymnasium-robotics' maps; goals as D4RL maze2d's).
    fps: control rate (100 Hz: MuJoCo timestep 0.01 s, frame_skip 1); informational, as in LeRobot.
    episode_length: max episode steps; ``None`` takes gymnasium-robotics' (umaze 300, medium 600, large 800).
    render_width / render_height: size of the rgb frames of the eval videos.
    """

    maze: str = "medium"
    fps: int = 100
    episode_length: int | None = None
    render_width: int = 256
    render_height: int = 256
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        maze = get_maze(self.maze)
        if self.episode_length is None:
            self.episode_length = maze.episode_length
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        layout = pointmaze_layout()
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(layout.action_dim,)),
            ENV_AGENT_POS: PolicyFeature(type=FeatureType.STATE, shape=(layout.state_dim,)),
            ENV_ENVIRONMENT_STATE: PolicyFeature(type=FeatureType.ENV, shape=(layout.environment_state_dim,)),
        }
        self.features_map = {ACTION: ACTION, ENV_AGENT_POS: OBS_STATE, ENV_ENVIRONMENT_STATE: OBS_ENV_STATE}

    @property
    def gym_kwargs(self) -> dict:
        return {"maze": self.maze, "episode_length": self.episode_length, "terminate_on_success": True,
                "render_mode": "rgb_array", "width": self.render_width, "height": self.render_height}

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from .d4rl_envs import env_factory, make_vector_env
        from .pointmaze_env import PointMazeGoalEnv

        vec = make_vector_env(env_factory(PointMazeGoalEnv, **self.gym_kwargs), n_envs, use_async_envs)
        return {self.type: {0: vec}}
