"""RoboSuite Lift / PickPlaceCan as a Gymnasium env with the shared GRALP feature layout.

Observations (``lerobot.envs.utils.preprocess_observation`` keys)::

    {"agent_pos":         float32 (9,)    -> observation.state             eef pos + eef quat (xyzw) + gripper qpos
     "environment_state": float32 (10|14,) -> observation.environment_state RoboSuite ``object-state``
     "pixels": {"agentview": uint8 (H, W, 3)}  -> observation.images.agentview   (obs_type "state+pixels")}

built by :class:`lerobot_gralp.data.robosuite_common.ObservationReader` exactly as the scripted collector and
the demo converters build their frames. Actions: 7-dim in [-1, 1] (OSC_POSE delta position, delta
axis-angle rotation, gripper -1 open / +1 close), clipped to the box before they reach RoboSuite.

Episodes terminate on task success (``info["is_success"]``) and are truncated (not terminated) at
``episode_length``. Reward: RoboSuite's sparse task reward (1.0 on success) or, with ``dense_reward``, its
staged shaping.

Seeding: RoboSuite 1.5.1 samples initial object poses and robot joint noise from NumPy's *global* RNG. The
env keeps its own copy of that RNG state and swaps it in around every RoboSuite call, so ``reset(seed=s)``
draws what ``np.random.seed(s); env.reset()`` draws on raw RoboSuite, is independent of other envs in the
process (sync vector envs) and leaves the caller's global RNG untouched; unseeded resets continue the
seeded stream. The model itself (Lift's cube size) is built once, from a fixed seed
(``robosuite_common.make_env``), so the same seed gives the same initial state in every process.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_gralp.data import robosuite_common as rc
from lerobot_gralp.data.layout import (
    ENV_AGENT_POS,
    ENV_ENVIRONMENT_STATE,
    ENV_PIXELS,
    ROBOSUITE_ACTION_DIM,
    robosuite_layout,
)

OBS_TYPES = ("state", "state+pixels")


class RobosuiteGymEnv(gym.Env):
    """Gymnasium wrapper of a RoboSuite manipulation task (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": rc.DEFAULT_CONTROL_FREQ}

    def __init__(
        self,
        task: str = "Lift",
        robot: str = rc.DEFAULT_ROBOT,
        controller: str = rc.DEFAULT_CONTROLLER,
        episode_length: int | None = None,
        control_freq: int = rc.DEFAULT_CONTROL_FREQ,
        obs_type: str = "state",
        camera_name: str = rc.DEFAULT_CAMERA,
        observation_height: int = rc.DEFAULT_IMAGE_SIZE[0],
        observation_width: int = rc.DEFAULT_IMAGE_SIZE[1],
        render_mode: str | None = "rgb_array",
        render_camera: str = rc.DEFAULT_CAMERA,
        visualization_height: int = 256,
        visualization_width: int = 256,
        dense_reward: bool = False,
        terminate_on_success: bool = True,
        raw_env_wrapper: Callable[[Any], Any] | None = None,
    ):
        """
        Args:
            task: ``Lift`` or ``PickPlaceCan``.
            episode_length: the horizon in steps (default per task, see ``robosuite_common.DEFAULT_HORIZON``).
            control_freq: RoboSuite control frequency in Hz (also ``metadata["render_fps"]``).
            obs_type: ``state`` or ``state+pixels`` (adds ``camera_name`` frames).
            render_mode: ``rgb_array`` (``render()`` returns frames of ``render_camera``) or None.
            terminate_on_success: end the episode on the first success step (the layout's convention).
            raw_env_wrapper: wraps the raw RoboSuite env once built, e.g. RoboSuite's ``DataCollectionWrapper``
                (the scripted collector uses it to write a ``demo.hdf5``).
        """
        super().__init__()
        rc.check_task(task)
        if obs_type not in OBS_TYPES:
            raise ValueError(f"unknown obs_type '{obs_type}'; supported: {list(OBS_TYPES)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode '{render_mode}'; supported: {self.metadata['render_modes']}")
        self.task = task
        self.task_description = rc.task_text(task)
        self.robot = robot
        self.controller = controller
        self.control_freq = int(control_freq)
        self.episode_length = int(episode_length) if episode_length is not None else rc.default_horizon(task)
        self._max_episode_steps = self.episode_length  # read by lerobot-eval's rollout()
        self.obs_type = obs_type
        self.cameras: tuple[str, ...] = (camera_name,) if obs_type == "state+pixels" else ()
        self.image_size = (int(observation_height), int(observation_width))
        self.render_mode = render_mode
        self.render_camera = render_camera
        self.visualization_size = (int(visualization_height), int(visualization_width))
        self.dense_reward = bool(dense_reward)
        self.terminate_on_success = bool(terminate_on_success)
        self._raw_env_wrapper = raw_env_wrapper
        self.metadata = {**type(self).metadata, "render_fps": self.control_freq}

        layout = robosuite_layout(task, self.cameras, self.image_size)
        obs_spaces: dict[str, spaces.Space] = {
            ENV_AGENT_POS: spaces.Box(-np.inf, np.inf, shape=(layout.state_dim,), dtype=np.float32),
            ENV_ENVIRONMENT_STATE: spaces.Box(
                -np.inf, np.inf, shape=(layout.environment_state_dim,), dtype=np.float32
            ),
        }
        if self.cameras:
            obs_spaces[ENV_PIXELS] = spaces.Dict(
                {cam: spaces.Box(0, 255, shape=(*self.image_size, 3), dtype=np.uint8) for cam in self.cameras}
            )
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ROBOSUITE_ACTION_DIM,), dtype=np.float32)

        self._env: Any = None  # the RoboSuite env, possibly wrapped by raw_env_wrapper
        self._base: Any = None  # the unwrapped RoboSuite env
        self._reader = rc.ObservationReader(self.cameras, self.image_size)
        self._sim_rng_state: dict | None = None
        self._steps = 0
        self.raw_observation: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------------------------------
    # RoboSuite access
    # ------------------------------------------------------------------------------------------
    def _ensure_env(self) -> None:
        """Build the RoboSuite env on first use (inside the worker process for async vector envs)."""
        if self._env is not None:
            return
        self._base = rc.make_env(
            self.task,
            robot=self.robot,
            controller=self.controller,
            horizon=self.episode_length,
            control_freq=self.control_freq,
            dense_reward=self.dense_reward,
            offscreen=bool(self.cameras) or self.render_mode == "rgb_array",
        )
        self._env = self._raw_env_wrapper(self._base) if self._raw_env_wrapper is not None else self._base

    @property
    def robosuite_env(self) -> Any:
        """The unwrapped RoboSuite env (privileged state for scripted experts; built on first access)."""
        self._ensure_env()
        return self._base

    @contextmanager
    def _robosuite_rng(self) -> Iterator[None]:
        """Run RoboSuite with this env's copy of NumPy's global RNG state."""
        if self._sim_rng_state is None:
            self._sim_rng_state = np.random.RandomState(int(self.np_random.integers(2**32))).get_state()
        outer = np.random.get_state()
        np.random.set_state(self._sim_rng_state)
        try:
            yield
        finally:
            self._sim_rng_state = np.random.get_state()
            np.random.set_state(outer)

    def _observation(self) -> dict[str, Any]:
        self.raw_observation, obs = self._reader.read(self._base)
        return obs

    # ------------------------------------------------------------------------------------------
    # Gymnasium API
    # ------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._ensure_env()
        if seed is not None:
            self._sim_rng_state = np.random.RandomState(seed % 2**32).get_state()
        with self._robosuite_rng():
            self._env.reset()
        self._steps = 0
        self._reader.reset()
        return self._observation(), {"is_success": False}

    def step(self, action: np.ndarray):
        if self._env is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"expected an action of shape {self.action_space.shape}, got {action.shape}")
        action = np.clip(action, self.action_space.low, self.action_space.high)
        with self._robosuite_rng():
            self._env.step(action)
        self._steps += 1
        obs = self._observation()
        # RoboSuite's step computed its reward before the final kinematics update: recompute reward and
        # success on the state the observation was read from (as the replay converter does).
        reward = self._base.reward(action)
        success = bool(self._base._check_success())
        terminated = success and self.terminate_on_success
        truncated = (not terminated) and self._steps >= self.episode_length
        return obs, float(reward), terminated, truncated, {"is_success": success}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        self._ensure_env()
        return rc.render_camera(self._base, self.render_camera, *self.visualization_size)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = self._base = None
