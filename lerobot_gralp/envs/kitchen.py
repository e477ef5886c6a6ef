"""``--env.type=kitchen``: D4RL Franka Kitchen for ``lerobot-eval``.

Light to import: the simulator is only loaded inside :meth:`KitchenEnvConfig.create_envs`. The envs are
:class:`lerobot_gralp.envs.d4rl_envs.KitchenD4RLEnv` (gymnasium-robotics ``FrankaKitchen-v1`` with D4RL's
subtask set, observation noise and reward). ``agent_pos`` (robot qpos, 9) maps to ``observation.state`` and
``environment_state`` (object qpos, 21) to ``observation.environment_state``: the layout that
``gralp-convert d4rl --env kitchen`` and ``gralp-convert minari`` write.

The return of an episode is the number of subtasks completed (0-4); ``gralp-eval`` reports it and the
D4RL-normalized score (``100 * subtasks / 4``) in ``d4rl_score.json``.

Example::

    lerobot-eval --policy.path=CKPT --env.type=kitchen --env.task=complete --eval.n_episodes=10
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from ..data.layout import (
    ENV_AGENT_POS,
    ENV_ENVIRONMENT_STATE,
    KITCHEN_ACTION_DIM,
    KITCHEN_OBJECT_QPOS_DIM,
    KITCHEN_ROBOT_QPOS_DIM,
)
from .d4rl_specs import TASKS, kitchen_noise_ratios, kitchen_tasks


@EnvConfig.register_subclass("kitchen")
@dataclass
class KitchenEnvConfig(EnvConfig):
    """D4RL kitchen.

    task: D4RL dataset family whose subtasks are evaluated: ``complete`` or ``partial`` (microwave, kettle,
        light switch, slide cabinet; the same env) or ``mixed`` (microwave, kettle, bottom burner, light
        switch).
    fps: control rate, 12 (one step is 40 MuJoCo steps of 2 ms = 12.5 Hz; LeRobot needs an integer and
        gymnasium-robotics declares 12); informational.
    episode_length: max episode steps; ``None`` takes D4RL's 280.
    observation_noise: D4RL's uniform observation noise on robot and object joints (on in D4RL).
    robot_noise_ratio / object_noise_ratio: the noise's ratios (``None``: D4RL's 0.1 each; the object ratio
        scales D4RL's per-joint amplitudes). Minari's FrankaKitchen-v1 datasets were made with
        gymnasium-robotics' defaults, 0.01 and 0.0005: the converters record the data's ratios in
        ``meta/gralp.json``; ``gralp-eval`` takes them when both are left unset and warns when set ones differ.
    render_width / render_height: size of the rgb frames of the eval videos.
    fast_render: render without shadows and reflections (about 10x faster software rendering on a CPU;
        ``lerobot-eval`` renders every step of the first 10 episodes). Physics is unaffected.
    """

    task: str | None = "complete"
    fps: int = TASKS["kitchen"].fps
    episode_length: int | None = None
    observation_noise: bool = True
    robot_noise_ratio: float | None = None
    object_noise_ratio: float | None = None
    render_width: int = 256
    render_height: int = 256
    fast_render: bool = True
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        kitchen_tasks(self.task)  # validates
        kitchen_noise_ratios(self.observation_noise, self.robot_noise_ratio, self.object_noise_ratio)  # validates
        if self.episode_length is None:
            self.episode_length = TASKS["kitchen"].max_episode_steps
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(KITCHEN_ACTION_DIM,)),
            ENV_AGENT_POS: PolicyFeature(type=FeatureType.STATE, shape=(KITCHEN_ROBOT_QPOS_DIM,)),
            ENV_ENVIRONMENT_STATE: PolicyFeature(type=FeatureType.ENV, shape=(KITCHEN_OBJECT_QPOS_DIM,)),
        }
        self.features_map = {ACTION: ACTION, ENV_AGENT_POS: OBS_STATE, ENV_ENVIRONMENT_STATE: OBS_ENV_STATE}

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "max_episode_steps": self.episode_length,
            "observation_noise": self.observation_noise,
            "robot_noise_ratio": self.robot_noise_ratio,
            "object_noise_ratio": self.object_noise_ratio,
            "render_mode": "rgb_array",
            "width": self.render_width,
            "height": self.render_height,
            "fast_render": self.fast_render,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from .d4rl_envs import KitchenD4RLEnv, env_factory, make_vector_env

        vec = make_vector_env(env_factory(KitchenD4RLEnv, **self.gym_kwargs), n_envs, use_async_envs)
        return {self.type: {0: vec}}
