"""``--env.type=robosuite``: RoboSuite Lift / PickPlaceCan for ``lerobot-eval``.

Example::

    lerobot-eval --policy.path=CKPT --env.type=robosuite --env.task=Lift \\
        --eval.n_episodes=25 --eval.batch_size=5 --seed=0

The observations use the shared feature layout (:mod:`lerobot_gralp.data.layout`) through the same code as
the converters and the scripted collector, so a policy trained on ``gralp-convert robosuite|robomimic`` or
``gralp-collect robosuite`` data evaluates with no remapping. This module stays light to import: RoboSuite
and MuJoCo are imported when the first env is built.

Gymnasium id: ``gralp/Robosuite-v0`` (``gym.make("gralp/Robosuite-v0", task="PickPlaceCan")``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import registry as gym_registry
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_gralp.data.layout import (
    ENV_AGENT_POS,
    ENV_ENVIRONMENT_STATE,
    ENV_PIXELS,
    ROBOSUITE_OBJECT_DIMS,
    robosuite_layout,
)

GYM_ID = "gralp/Robosuite-v0"
_ENTRY_POINT = "lerobot_gralp.envs.robosuite_env:RobosuiteGymEnv"
_OBS_TYPES = ("state", "state+pixels")

if GYM_ID not in gym_registry:
    gym.register(id=GYM_ID, entry_point=_ENTRY_POINT, nondeterministic=False)


@EnvConfig.register_subclass("robosuite")
@dataclass
class RobosuiteEnvConfig(EnvConfig):
    """RoboSuite manipulation task (Panda + OSC_POSE by default) in the shared GRALP layout.

    ``fps`` is RoboSuite's control frequency (Hz): datasets written by the converters/collector use it as
    their fps, and eval videos play at it.
    """

    task: str = "Lift"  # Lift | PickPlaceCan
    fps: int = 20  # RoboSuite control frequency
    robot: str = "Panda"
    controller: str = "OSC_POSE"
    #: steps before truncation; None: Lift 200, PickPlaceCan 400
    episode_length: int | None = None
    obs_type: str = "state"  # state | state+pixels (adds an agentview camera)
    camera_name: str = "agentview"
    observation_height: int = 84
    observation_width: int = 84
    render_mode: str = "rgb_array"
    render_camera: str = "agentview"  # camera of the eval videos
    visualization_height: int = 256
    visualization_width: int = 256
    dense_reward: bool = False  # RoboSuite's staged shaping instead of the sparse 1-on-success reward
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in ROBOSUITE_OBJECT_DIMS:
            raise ValueError(f"unknown RoboSuite task '{self.task}'; supported: {sorted(ROBOSUITE_OBJECT_DIMS)}")
        if self.obs_type not in _OBS_TYPES:
            raise ValueError(f"unknown obs_type '{self.obs_type}'; supported: {list(_OBS_TYPES)}")
        cameras = (self.camera_name,) if self.obs_type == "state+pixels" else ()
        layout = robosuite_layout(self.task, cameras, (self.observation_height, self.observation_width))
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(layout.action_dim,)),
            ENV_AGENT_POS: PolicyFeature(type=FeatureType.STATE, shape=(layout.state_dim,)),
            ENV_ENVIRONMENT_STATE: PolicyFeature(type=FeatureType.ENV, shape=(layout.environment_state_dim,)),
        }
        self.features_map = {
            ACTION: ACTION,
            ENV_AGENT_POS: OBS_STATE,
            ENV_ENVIRONMENT_STATE: OBS_ENV_STATE,
        }
        for cam in cameras:
            key = f"{ENV_PIXELS}/{cam}"
            self.features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(*layout.image_size, 3))
            self.features_map[key] = f"{OBS_IMAGES}.{cam}"

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "robot": self.robot,
            "controller": self.controller,
            "episode_length": self.episode_length,
            "control_freq": self.fps,
            "obs_type": self.obs_type,
            "camera_name": self.camera_name,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "render_mode": self.render_mode,
            "render_camera": self.render_camera,
            "visualization_height": self.visualization_height,
            "visualization_width": self.visualization_width,
            "dense_reward": self.dense_reward,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """``{task: {0: VectorEnv}}`` with ``n_envs`` sub-envs.

        Sub-envs are wrapped in LeRobot's ``FreezeAfterEpisodeEnd`` and use next-step autoreset, so a
        sub-env that finished early costs nothing while the batch's slowest episode runs. Each sub-env
        is seeded by ``lerobot-eval`` (``--seed`` + episode index), so results do not depend on the batch size.
        """
        from lerobot.envs.utils import freeze_after_episode_end

        from .robosuite_env import RobosuiteGymEnv

        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        make_one = functools.partial(RobosuiteGymEnv, **self.gym_kwargs)
        factories = [freeze_after_episode_end(make_one) for _ in range(n_envs)]
        mode = gym.vector.AutoresetMode.NEXT_STEP
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(factories, context="forkserver", autoreset_mode=mode)
        else:
            vec = gym.vector.SyncVectorEnv(factories, autoreset_mode=mode)
        return {self.task: {0: vec}}
