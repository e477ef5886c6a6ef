"""Gymnasium envs for D4RL Adroit and Kitchen, built on gymnasium-robotics, with D4RL's reward and success.

They wrap gymnasium-robotics ``AdroitHand*-v1`` and ``FrankaKitchen-v1`` (the maintained ports of the
mujoco_py envs D4RL was recorded in) and differ from them where D4RL does:

Adroit (:class:`AdroitD4RLEnv`), following D4RL ``d4rl/hand_manipulation_suite/{pen,door,hammer,relocate}_v0.py``:

* **Reward**: recomputed from the simulator state after each step with D4RL's formula
  (:func:`d4rl_adroit_reward`). gymnasium-robotics 1.2.1 - 1.4.2 flip the sign of the first, "hand to
  object" term of door (``0.1 * |palm - handle|``), hammer (``0.1 * |palm - hammer|``) and relocate
  (``0.1 * |palm - ball|``); D4RL subtracts it (gymnasium-robotics PR #220 fixed it in the ``-v2`` envs).
  Pen is identical. The D4RL reference scores are only meaningful with D4RL's reward.
* **Termination**: D4RL's pen ends the episode when the pen falls (object height < 0.075, with the -5
  penalty); D4RL's reference returns (``scripts/reference_scores/adroit_expert.py``) stop there too.
  Door, hammer and relocate never terminate. Horizons are D4RL's (pen 100, others 200), not
  gymnasium-robotics' 200.
* **Success**: ``info["is_success"]`` is D4RL's ``evaluate_success`` for the episode so far:
  ``goal_achieved`` on more than 20 (pen) / 25 (others) steps. It only ever turns on, so the value in
  the final info (what ``lerobot-eval`` reads) is the episode's flag. Success does not end the episode
  (D4RL does not either). ``info["goal_achieved"]`` is the per-step flag.

Kitchen (:class:`KitchenD4RLEnv`), following D4RL ``d4rl/kitchen/kitchen_envs.py`` and
``adept_envs/franka/{kitchen_multitask_v0.py, robot/franka_robot.py}``:

* **Subtasks**: D4RL's sets (complete / partial: microwave, kettle, light switch, slide cabinet; mixed:
  microwave, kettle, bottom burner, light switch), not gymnasium-robotics' default of all seven.
* **Observation noise as D4RL**: robot joints ``+ 0.1 * pos_noise_amp * U(-1, 1)`` (gymnasium-robotics'
  ``robot_noise_ratio=0.1``; it also feeds the velocity controller, as in D4RL), objects
  ``+ 0.1 * pos_noise_amp[qpos9..qpos29] * U(-1, 1)`` (D4RL's ``robot_noise_ratio * robot_pos_noise_amp[-n_obj:]``;
  gymnasium-robotics uses a 0.0005 ratio and amplitudes shifted by one joint, so the object noise is
  added here from the env's seeded ``np_random``).
* **Reward**: D4RL's: +1 on the step a subtask first comes within ``BONUS_THRESH`` of its goal, measured
  on the *noisy* object observation; completed subtasks are removed; the episode terminates when all
  are done. The return is the number of completed subtasks. ``info["is_success"]``: all done.
  (D4RL's *datasets* were relabelled with a Markovian reward, the count of subtasks in their goal state
  on every frame: the converters keep the file's rewards, the env gives D4RL's eval reward.)

Observations go through :mod:`lerobot_gralp.data.layout` exactly as the converters' frames do:
``{"agent_pos": adroit_state(obs)}`` for Adroit, and for Kitchen the D4RL 60-dim vector (robot qpos,
object qpos, goal) split by ``kitchen_from_d4rl`` into ``agent_pos`` (9) and ``environment_state`` (21).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..data.layout import (
    ENV_AGENT_POS,
    ENV_ENVIRONMENT_STATE,
    KITCHEN_ACTION_DIM,
    KITCHEN_OBJECT_QPOS_DIM,
    KITCHEN_ROBOT_QPOS_DIM,
    adroit_state,
    kitchen_from_d4rl,
)
from .d4rl_specs import (
    TASKS,
    adroit_dims,
    adroit_task,
    adroit_task_text,
    kitchen_completed,
    kitchen_goal_vector,
    kitchen_noise_ratios,
    kitchen_task_text,
    kitchen_tasks,
)
from .rendering import ensure_mujoco_gl

DEFAULT_RENDER_SIZE = 256


def _make_gymnasium_robotics_env(gym_id: str, **kwargs) -> gym.Env:
    """The raw (unwrapped) gymnasium-robotics env: no TimeLimit, no checker, D4RL logic added on top."""
    ensure_mujoco_gl()
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(gym_id, disable_env_checker=True, **kwargs).unwrapped


def _apply_fast_render(model: Any) -> None:
    """No shadows, no reflections: software (CPU) rendering of these scenes gets about 10x faster
    (Kitchen 256x256: 0.9 s -> 0.08 s per frame here). Visual-only model fields; physics is unchanged."""
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")


# ----------------------------------------------------------------------------------------------
# Adroit
# ----------------------------------------------------------------------------------------------
def d4rl_adroit_reward(task: str, env: Any) -> tuple[float, bool, bool]:
    """D4RL's (reward, goal_achieved, pen_dropped) for the current state of a gymnasium-robotics Adroit env.

    Transcribes ``step()`` of D4RL ``{pen,door,hammer,relocate}_v0.py`` (``ADD_BONUS_REWARDS = True``),
    reading the same bodies and sites through gymnasium-robotics' ids.
    """
    d = env.data
    if task == "pen":
        obj_pos = d.xpos[env.obj_body_id].ravel()
        desired_loc = d.site_xpos[env.eps_ball_site_id].ravel()
        obj_orien = (d.site_xpos[env.obj_t_site_id] - d.site_xpos[env.obj_b_site_id]) / env.pen_length
        desired_orien = (d.site_xpos[env.tar_t_site_id] - d.site_xpos[env.tar_b_site_id]) / env.tar_length
        dist = float(np.linalg.norm(obj_pos - desired_loc))
        orien_similarity = float(np.dot(obj_orien, desired_orien))
        reward = -dist + orien_similarity
        if dist < 0.075 and orien_similarity > 0.9:
            reward += 10
        if dist < 0.075 and orien_similarity > 0.95:
            reward += 50
        dropped = bool(obj_pos[2] < 0.075)
        if dropped:
            reward -= 5
        return float(reward), bool(dist < 0.075 and orien_similarity > 0.95), dropped
    if task == "door":
        handle_pos = d.site_xpos[env.handle_site_id].ravel()
        palm_pos = d.site_xpos[env.grasp_site_id].ravel()
        door_pos = float(d.qpos[env.door_hinge_addrs])
        reward = -0.1 * np.linalg.norm(palm_pos - handle_pos)
        reward += -0.1 * (door_pos - 1.57) * (door_pos - 1.57)
        reward += -1e-5 * np.sum(d.qvel**2)
        if door_pos > 0.2:
            reward += 2
        if door_pos > 1.0:
            reward += 8
        if door_pos > 1.35:
            reward += 10
        return float(reward), bool(door_pos >= 1.35), False
    if task == "hammer":
        obj_pos = d.xpos[env.obj_body_id].ravel()
        palm_pos = d.site_xpos[env.S_grasp_site_id].ravel()
        tool_pos = d.site_xpos[env.tool_site_id].ravel()
        target_pos = d.site_xpos[env.target_obj_site_id].ravel()
        goal_pos = d.site_xpos[env.goal_site_id].ravel()
        nail_dist = float(np.linalg.norm(target_pos - goal_pos))
        reward = -0.1 * np.linalg.norm(palm_pos - obj_pos)
        reward -= np.linalg.norm(tool_pos - target_pos)
        reward -= 10 * nail_dist
        reward -= 1e-2 * np.linalg.norm(d.qvel.ravel())
        if obj_pos[2] > 0.04 and tool_pos[2] > 0.04:
            reward += 2
        if nail_dist < 0.020:
            reward += 25
        if nail_dist < 0.010:
            reward += 75
        return float(reward), bool(nail_dist < 0.010), False
    if task == "relocate":
        obj_pos = d.xpos[env.obj_body_id].ravel()
        palm_pos = d.site_xpos[env.S_grasp_site_id].ravel()
        target_pos = d.site_xpos[env.target_obj_site_id].ravel()
        obj_dist = float(np.linalg.norm(obj_pos - target_pos))
        reward = -0.1 * np.linalg.norm(palm_pos - obj_pos)
        if obj_pos[2] > 0.04:
            reward += 1.0
            reward += -0.5 * np.linalg.norm(palm_pos - target_pos)
            reward += -0.5 * obj_dist
        if obj_dist < 0.1:
            reward += 10.0
        if obj_dist < 0.05:
            reward += 20.0
        return float(reward), bool(obj_dist < 0.1), False
    raise ValueError(f"unknown Adroit task '{task}'")


class _GymnasiumRoboticsWrapper(gym.Env):
    """Rendering and closing of the wrappers around a gymnasium-robotics env ``self._inner`` (D4RL, PointMaze)."""

    render_mode: str | None
    _inner: gym.Env

    def render(self):
        if self.render_mode is None:
            return None
        return np.asarray(self._inner.render(), dtype=np.uint8)

    def close(self):
        self._inner.close()


class AdroitD4RLEnv(_GymnasiumRoboticsWrapper):
    """D4RL ``pen/door/hammer/relocate`` on gymnasium-robotics ``AdroitHand*-v1`` (see the module docstring).

    Observation: ``{"agent_pos": float32 (obs_dim,)}``, the full D4RL observation vector. Action: the
    D4RL action in [-1, 1] (float32). ``render()`` returns an (height, width, 3) uint8 frame, without
    shadows and reflections unless ``fast_render=False``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": TASKS["pen"].fps}

    def __init__(
        self,
        task: str = "pen",
        max_episode_steps: int | None = None,
        render_mode: str | None = "rgb_array",
        width: int = DEFAULT_RENDER_SIZE,
        height: int = DEFAULT_RENDER_SIZE,
        fast_render: bool = True,
    ):
        spec = adroit_task(task)
        _check_render_mode(render_mode)
        self.task = task
        self.task_description = adroit_task_text(task)
        self.render_mode = render_mode
        self._spec = spec
        self._max_episode_steps = int(max_episode_steps or spec.max_episode_steps)
        self._inner = _make_gymnasium_robotics_env(spec.gym_id, render_mode=render_mode, width=width, height=height)
        if fast_render:
            _apply_fast_render(self._inner.model)
        obs_dim, act_dim = adroit_dims(task)
        self.observation_space = spaces.Dict(
            {ENV_AGENT_POS: spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)}
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(act_dim,), dtype=np.float32)
        self._steps = 0
        self._goal_steps = 0

    @property
    def sim(self) -> Any:
        """The wrapped gymnasium-robotics env (its ``data``, ``model``, ``get_env_state()``...)."""
        return self._inner

    def _obs(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        return {ENV_AGENT_POS: adroit_state(np.array(raw, copy=True), self.task)}

    def _info(self, goal_achieved: bool) -> dict[str, Any]:
        return {
            "is_success": bool(self._goal_steps > self._spec.success_min_steps),
            "goal_achieved": bool(goal_achieved),
            "goal_achieved_steps": int(self._goal_steps),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        inner_options = None
        if options and "initial_state_dict" in options:  # gymnasium-robotics' state restore
            inner_options = {"initial_state_dict": options["initial_state_dict"]}
        raw, _ = self._inner.reset(seed=seed, options=inner_options)
        self._steps = 0
        self._goal_steps = 0
        return self._obs(raw), self._info(False)

    def step(self, action):
        raw, _gym_reward, _, _, _ = self._inner.step(np.asarray(action, dtype=np.float64))
        reward, goal_achieved, dropped = d4rl_adroit_reward(self.task, self._inner)
        self._steps += 1
        self._goal_steps += int(goal_achieved)
        terminated = bool(self.task == "pen" and dropped)
        truncated = bool(self._steps >= self._max_episode_steps)
        return self._obs(raw), reward, terminated, truncated, self._info(goal_achieved)


# ----------------------------------------------------------------------------------------------
# Kitchen
# ----------------------------------------------------------------------------------------------
def _d4rl_object_noise_amp() -> np.ndarray:
    """``pos_noise_amp`` of config joints qpos9..qpos29 (the 21 object dofs in D4RL's 30-dof config).

    Read from gymnasium-robotics' ``franka_config.xml``, which is D4RL's ``franka_config.xml`` unchanged.
    """
    import gymnasium_robotics.envs.franka_kitchen as fk
    from gymnasium_robotics.envs.franka_kitchen import utils as kitchen_utils

    config = Path(fk.__file__).parent.parent / "assets" / "kitchen_franka" / "franka_assets" / "franka_config.xml"
    root, _ = kitchen_utils.get_config_root_node(config_file_name=str(config))
    start = KITCHEN_ROBOT_QPOS_DIM
    amps = [
        float(kitchen_utils.read_config_from_node(root, f"qpos{i}", "pos_noise_amp", float)[0])
        for i in range(start, start + KITCHEN_OBJECT_QPOS_DIM)
    ]
    return np.asarray(amps)


class KitchenD4RLEnv(_GymnasiumRoboticsWrapper):
    """D4RL kitchen on gymnasium-robotics ``FrankaKitchen-v1`` (see the module docstring).

    Observation: ``{"agent_pos": robot qpos (9), "environment_state": object qpos (21)}`` (float32,
    with D4RL's noise unless ``observation_noise=False``). Action: 9 joint velocities in [-1, 1].
    ``render()``: (height, width, 3) uint8, without shadows and reflections unless ``fast_render=False``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": TASKS["kitchen"].fps}

    def __init__(
        self,
        task: str = "complete",
        max_episode_steps: int | None = None,
        observation_noise: bool = True,
        render_mode: str | None = "rgb_array",
        width: int = DEFAULT_RENDER_SIZE,
        height: int = DEFAULT_RENDER_SIZE,
        fast_render: bool = True,
        robot_noise_ratio: float | None = None,
        object_noise_ratio: float | None = None,
    ):
        _check_render_mode(render_mode)
        self.tasks = kitchen_tasks(task)
        self.task = task
        self.task_description = kitchen_task_text(self.tasks)
        self.render_mode = render_mode
        self.observation_noise = bool(observation_noise)
        self.robot_noise_ratio, self.object_noise_ratio = kitchen_noise_ratios(
            observation_noise, robot_noise_ratio, object_noise_ratio)
        self._max_episode_steps = int(max_episode_steps or TASKS["kitchen"].max_episode_steps)
        self._inner = _make_gymnasium_robotics_env(
            TASKS["kitchen"].gym_id,
            tasks_to_complete=list(self.tasks),
            terminate_on_tasks_completed=False,  # termination and reward are D4RL's, computed here
            remove_task_when_completed=False,
            robot_noise_ratio=self.robot_noise_ratio,
            object_noise_ratio=0.0,  # D4RL's object noise is added in _observe
            render_mode=render_mode,
            width=width,
            height=height,
        )
        if fast_render:
            _apply_fast_render(self._inner.model)
        amp = _d4rl_object_noise_amp()
        self._object_noise_amp = self.object_noise_ratio * amp
        self._goal = kitchen_goal_vector(self.tasks)
        self.observation_space = spaces.Dict(
            {
                ENV_AGENT_POS: spaces.Box(-np.inf, np.inf, shape=(KITCHEN_ROBOT_QPOS_DIM,), dtype=np.float32),
                ENV_ENVIRONMENT_STATE: spaces.Box(
                    -np.inf, np.inf, shape=(KITCHEN_OBJECT_QPOS_DIM,), dtype=np.float32
                ),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(KITCHEN_ACTION_DIM,), dtype=np.float32)
        self._remaining: list[str] = list(self.tasks)
        self._steps = 0
        self._d4rl_obs = np.zeros(KITCHEN_ROBOT_QPOS_DIM + KITCHEN_OBJECT_QPOS_DIM + self._goal.size)

    @property
    def sim(self) -> Any:
        """The wrapped gymnasium-robotics ``KitchenEnv`` (``data``, ``robot_env``...)."""
        return self._inner

    def d4rl_observation(self) -> np.ndarray:
        """The current observation in D4RL's 60-dim layout: noisy robot qpos, noisy object qpos, goal."""
        return self._d4rl_obs.copy()

    def _observe(self, robot_obs: np.ndarray) -> dict[str, np.ndarray]:
        robot_qpos = np.asarray(robot_obs[:KITCHEN_ROBOT_QPOS_DIM], dtype=np.float64)  # noisy (robot_env)
        noise = self.np_random.uniform(low=-1.0, high=1.0, size=KITCHEN_OBJECT_QPOS_DIM)
        obj_qpos = self._inner.data.qpos[KITCHEN_ROBOT_QPOS_DIM:].copy() + self._object_noise_amp * noise
        self._d4rl_obs = np.concatenate([robot_qpos, obj_qpos, self._goal])
        state, env_state = kitchen_from_d4rl(self._d4rl_obs)
        return {ENV_AGENT_POS: state.copy(), ENV_ENVIRONMENT_STATE: env_state.copy()}

    def _info(self) -> dict[str, Any]:
        done = len(self.tasks) - len(self._remaining)
        return {"is_success": bool(not self._remaining), "tasks_completed": int(done)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self._inner.reset(seed=seed)
        self._remaining = list(self.tasks)
        self._steps = 0
        return self._observe(obs["observation"]), self._info()

    def step(self, action):
        obs, _gym_reward, _, _, _ = self._inner.step(np.asarray(action, dtype=np.float64))
        out = self._observe(obs["observation"])
        obj_qpos = self._d4rl_obs[KITCHEN_ROBOT_QPOS_DIM : KITCHEN_ROBOT_QPOS_DIM + KITCHEN_OBJECT_QPOS_DIM]
        completions = kitchen_completed(obj_qpos, self._remaining)
        for element in completions:
            self._remaining.remove(element)
        self._steps += 1
        terminated = bool(not self._remaining)
        truncated = bool(self._steps >= self._max_episode_steps)
        return out, float(len(completions)), terminated, truncated, self._info()


# ----------------------------------------------------------------------------------------------
# Vector envs for lerobot-eval, gymnasium registration
# ----------------------------------------------------------------------------------------------
def make_vector_env(env_fn: Callable[[], gym.Env], n_envs: int, use_async_envs: bool = False) -> gym.vector.VectorEnv:
    """``n_envs`` copies of ``env_fn()`` as a vector env, the way ``lerobot-eval`` should step them.

    Each copy is wrapped in LeRobot's ``FreezeAfterEpisodeEnd`` (``lerobot.envs.utils``), and the vector
    env autoresets on the next step (as LeRobot's own lazy async envs do): ``lerobot-eval`` sums rewards
    up to one step past an episode's end, and a sub-env that ended early (a dropped pen, a finished
    kitchen) then contributes 0 there instead of a reward from a fresh episode.
    """
    from lerobot.envs.utils import freeze_after_episode_end

    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    fns = [freeze_after_episode_end(env_fn) for _ in range(n_envs)]
    mode = gym.vector.AutoresetMode.NEXT_STEP
    if use_async_envs and n_envs > 1:
        return gym.vector.AsyncVectorEnv(fns, context="forkserver", shared_memory=True, autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


GYM_IDS: dict[str, tuple[str, dict]] = {
    "gralp/AdroitPen-v0": ("AdroitD4RLEnv", {"task": "pen"}),
    "gralp/AdroitDoor-v0": ("AdroitD4RLEnv", {"task": "door"}),
    "gralp/AdroitHammer-v0": ("AdroitD4RLEnv", {"task": "hammer"}),
    "gralp/AdroitRelocate-v0": ("AdroitD4RLEnv", {"task": "relocate"}),
    "gralp/Kitchen-v0": ("KitchenD4RLEnv", {"task": "complete"}),
}


def register_envs() -> None:
    """Register the envs with gymnasium (``gym.make("gralp/AdroitPen-v0")``), with D4RL's horizons."""
    for gym_id, (cls_name, kwargs) in GYM_IDS.items():
        if gym_id in gym.registry:
            continue
        horizon = TASKS[kwargs["task"] if cls_name == "AdroitD4RLEnv" else "kitchen"].max_episode_steps
        gym.register(
            id=gym_id,
            entry_point=f"{__name__}:{cls_name}",
            kwargs=dict(kwargs),
            max_episode_steps=horizon,
        )


def env_factory(cls: type[gym.Env], **kwargs) -> Callable[[], gym.Env]:
    """A picklable zero-argument factory (for AsyncVectorEnv workers)."""
    return functools.partial(cls, **kwargs)
