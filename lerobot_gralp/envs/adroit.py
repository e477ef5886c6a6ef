"""``--env.type=adroit``: D4RL Adroit pen / door / hammer / relocate for ``lerobot-eval``.

Light to import: the simulator is only loaded inside :meth:`AdroitEnvConfig.create_envs`. The envs are
:class:`lerobot_gralp.envs.d4rl_envs.AdroitD4RLEnv` (gymnasium-robotics ``AdroitHand*-v1`` with D4RL's
reward, pen termination, horizon and success rule). Their ``agent_pos`` is the full D4RL observation,
which ``lerobot-eval`` maps to ``observation.state``: the layout ``gralp-convert d4rl|minari`` writes.

Example::

    lerobot-eval --policy.path=CKPT --env.type=adroit --env.task=pen --eval.n_episodes=25 \\
        --eval.batch_size=5 --seed=0
    gralp-eval ...same flags...   # also writes d4rl_score.json (D4RL-normalized score)
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from ..data.layout import ENV_AGENT_POS
from .d4rl_specs import TASKS, adroit_dims, adroit_task


@EnvConfig.register_subclass("adroit")
@dataclass
class AdroitEnvConfig(EnvConfig):
    """D4RL Adroit task.

    task: ``pen``, ``door``, ``hammer`` or ``relocate``.
    fps: control rate (100 Hz for every Adroit task: 5 MuJoCo steps of 2 ms); informational, as in LeRobot.
    episode_length: max episode steps; ``None`` takes D4RL's (pen 100, door / hammer / relocate 200).
    render_width / render_height: size of the rgb frames of the eval videos.
    fast_render: render without shadows and reflections (about 10x faster software rendering on a CPU;
        ``lerobot-eval`` renders every step of the first 10 episodes). Physics is unaffected.
    """

    task: str | None = "pen"
    fps: int = TASKS["pen"].fps
    episode_length: int | None = None
    render_width: int = 256
    render_height: int = 256
    fast_render: bool = True
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        spec = adroit_task(self.task)
        if self.episode_length is None:
            self.episode_length = spec.max_episode_steps
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        obs_dim, act_dim = adroit_dims(self.task)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(act_dim,)),
            ENV_AGENT_POS: PolicyFeature(type=FeatureType.STATE, shape=(obs_dim,)),
        }
        self.features_map = {ACTION: ACTION, ENV_AGENT_POS: OBS_STATE}

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "max_episode_steps": self.episode_length,
            "render_mode": "rgb_array",
            "width": self.render_width,
            "height": self.render_height,
            "fast_render": self.fast_render,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from .d4rl_envs import AdroitD4RLEnv, env_factory, make_vector_env

        vec = make_vector_env(env_factory(AdroitD4RLEnv, **self.gym_kwargs), n_envs, use_async_envs)
        return {self.type: {0: vec}}
