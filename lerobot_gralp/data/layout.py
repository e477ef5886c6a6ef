"""The one feature layout shared by every converter, the scripted collector and the eval envs.

A policy trained on a converted dataset must see exactly the same vectors when it is evaluated in
the matching env, so every source format and every env builds its frames through the functions here.

LeRobot keys (``lerobot.envs.utils.preprocess_observation`` maps env keys to policy keys at eval time:
``agent_pos`` -> ``observation.state``, ``environment_state`` -> ``observation.environment_state``,
``pixels[<cam>]`` -> ``observation.images.<cam>``):

=================================  ==============================================================
``observation.state``              robot proprioception (float32)
``observation.environment_state``  object / task state (float32), where the suite has one
``observation.images.<camera>``    optional HxWx3 uint8 camera frames (stored as video)
``observation.image``              the one camera of an env whose ``pixels`` is a bare array (MetaWorld)
``action``                         the env's action (float32)
``next.reward``                    reward received after ``action`` (float32, shape (1,))
``next.done``                      True on the last frame of an episode that *terminated*
                                   (success or a real terminal state), False on time-outs
``next.success``                   True on frames where the task is solved, where the source knows it
``task``                           natural-language task string
=================================  ==============================================================

Suites:

* **RoboSuite** (Panda, OSC_POSE): robomimic's standard low-dim set, so public robomimic datasets and
  live RoboSuite observations line up. ``observation.state`` = ``robot0_eef_pos`` (3) +
  ``robot0_eef_quat`` (4, xyzw) + ``robot0_gripper_qpos`` (2) = 9; ``observation.environment_state`` =
  ``object-state`` (robomimic calls it ``object``): Lift 10, PickPlaceCan 14.
* **Adroit** (D4RL ``pen/door/hammer/relocate``; gymnasium-robotics ``AdroitHand*-v1`` gives the same
  flat vector): ``observation.state`` = the full observation vector; no environment state.
* **Kitchen**: D4RL stores 60 dims = robot qpos (9) + object qpos (21) + goal (30); gymnasium-robotics
  ``FrankaKitchen-v1`` gives 59 = robot qpos (9) + robot qvel (9) + object qpos (21) + object qvel (20).
  The shared layout keeps what both have: ``observation.state`` = robot qpos (9),
  ``observation.environment_state`` = object qpos (21). The D4RL goal block is dropped: it is the same
  constant for every frame of a D4RL kitchen dataset (the fixed four-task goal), so it carries no
  information a policy could use, and the live env does not expose it in that form.
* **PointMaze** (gymnasium-robotics ``PointMaze_*-v3`` and the ``pointmaze`` eval env): the Dict-observation rule
  below, which gives ``observation.state`` = ``observation`` (x, y, vx, vy) and
  ``observation.environment_state`` = ``achieved_goal`` (x, y) + ``desired_goal`` (the goal's x, y); action = the
  force (2,).
* **MetaWorld** (``gralp-collect metaworld``, through LeRobot's own ``lerobot.envs.metaworld.MetaworldEnv`` with
  ``obs_type="pixels_agent_pos"``, the layout ``lerobot-eval --env.type=metaworld`` feeds a policy):
  ``observation.state`` = ``agent_pos`` (hand x, y, z and the gripper opening, 4); ``observation.image`` = the
  ``corner2`` camera, rendered at 480x480 and stored resized (``--image-size``, default 128x128); action (4,).
* **Any other Minari dataset** (``gralp-convert minari``, Box or Dict-of-Box spaces): a Box observation is
  ``observation.state``. A Dict observation is flattened by :func:`dict_observation_keys`, gymnasium-robotics'
  GoalEnv convention: ``observation.state`` = the ``observation`` entry (the agent's own state), and
  ``observation.environment_state`` = ``achieved_goal``, then ``desired_goal``, then every other entry in
  alphabetical order; without an ``observation`` entry, every entry in alphabetical order is
  ``observation.state``. Each entry is flattened (C order) before it is concatenated.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGES = "observation.images"
OBS_IMAGE = "observation.image"
ACTION = "action"
REWARD = "next.reward"
DONE = "next.done"
SUCCESS = "next.success"

# Env-side keys that lerobot.envs.utils.preprocess_observation maps to the policy keys above.
ENV_AGENT_POS = "agent_pos"
ENV_ENVIRONMENT_STATE = "environment_state"
ENV_PIXELS = "pixels"

# ----------------------------------------------------------------------------------------------
# RoboSuite
# ----------------------------------------------------------------------------------------------
ROBOSUITE_STATE_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
ROBOSUITE_STATE_DIMS: tuple[int, ...] = (3, 4, 2)
#: live RoboSuite key -> robomimic hdf5 key for the object block
ROBOSUITE_OBJECT_KEY = "object-state"
ROBOMIMIC_OBJECT_KEY = "object"
ROBOSUITE_OBJECT_DIMS: dict[str, int] = {"Lift": 10, "PickPlaceCan": 14}
#: the ``object-state`` dims RoboSuite computes from its observation cache (PickPlace's ``Can_to_robot0_eef_pos``
#: and ``_quat``): zero on the first frame of an episode in RoboSuite's env, the current relative pose in the eval
#: env and the collector (:mod:`lerobot_gralp.data.robosuite_common`, which fills the cache from the first frame),
#: whatever was cached before in robomimic's ``dataset_states_to_obs`` (it resets the env to a random state
#: before setting the demo's first state)
ROBOSUITE_CACHED_OBJECT_DIMS: dict[str, slice] = {"PickPlaceCan": slice(0, 7)}
#: the object's world position inside ``object-state``: Lift's ``cube_pos`` leads it, PickPlaceCan's ``Can_pos``
#: follows the relative pose
ROBOSUITE_OBJECT_POS_DIMS: dict[str, slice] = {"Lift": slice(0, 3), "PickPlaceCan": slice(7, 10)}
ROBOSUITE_ACTION_DIM = 7
ROBOSUITE_TASK_TEXT: dict[str, str] = {
    "Lift": "lift the cube",
    "PickPlaceCan": "pick up the can and place it in the bin",
}


def robosuite_state(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """``observation.state`` from a RoboSuite observation dict (live env or robomimic ``obs/`` group)."""
    missing = [k for k in ROBOSUITE_STATE_KEYS if k not in obs]
    if missing:
        raise KeyError(f"RoboSuite observation lacks {missing}; expected keys {list(ROBOSUITE_STATE_KEYS)}")
    parts = [np.asarray(obs[k], dtype=np.float32) for k in ROBOSUITE_STATE_KEYS]
    return np.concatenate(parts, axis=-1)


def robosuite_environment_state(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """``observation.environment_state`` from a live ``object-state`` or a robomimic ``object`` key."""
    for key in (ROBOSUITE_OBJECT_KEY, ROBOMIMIC_OBJECT_KEY):
        if key in obs:
            return np.asarray(obs[key], dtype=np.float32)
    raise KeyError(
        f"RoboSuite observation lacks the object block: expected '{ROBOSUITE_OBJECT_KEY}' (live env) "
        f"or '{ROBOMIMIC_OBJECT_KEY}' (robomimic hdf5)"
    )


# ----------------------------------------------------------------------------------------------
# Adroit (D4RL / gymnasium-robotics)
# ----------------------------------------------------------------------------------------------
ADROIT_OBS_DIMS: dict[str, int] = {"pen": 45, "door": 39, "hammer": 46, "relocate": 39}
ADROIT_ACTION_DIMS: dict[str, int] = {"pen": 24, "door": 28, "hammer": 26, "relocate": 30}
ADROIT_TASK_TEXT: dict[str, str] = {
    "pen": "reorient the pen to the goal orientation",
    "door": "open the door",
    "hammer": "hammer the nail into the board",
    "relocate": "move the ball to the target",
}


def adroit_state(obs: np.ndarray, env: str) -> np.ndarray:
    """``observation.state`` for Adroit: the full D4RL / gymnasium-robotics observation vector."""
    obs = np.asarray(obs, dtype=np.float32)
    expected = ADROIT_OBS_DIMS[env]
    if obs.shape[-1] != expected:
        raise ValueError(f"Adroit '{env}' observation has {obs.shape[-1]} dims, expected {expected}")
    return obs


# ----------------------------------------------------------------------------------------------
# Kitchen
# ----------------------------------------------------------------------------------------------
KITCHEN_ROBOT_QPOS_DIM = 9
KITCHEN_OBJECT_QPOS_DIM = 21
KITCHEN_ACTION_DIM = 9
KITCHEN_D4RL_OBS_DIM = 60  # robot qpos 9 + object qpos 21 + goal 30
KITCHEN_GYMNASIUM_OBS_DIM = 59  # robot qpos 9 + robot qvel 9 + object qpos 21 + object qvel 20
KITCHEN_TASK_TEXT = "open the microwave, move the kettle, turn on the light and slide the cabinet"


def kitchen_from_d4rl(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(state, environment_state) from a D4RL 60-dim kitchen observation (batch dims allowed)."""
    obs = np.asarray(obs, dtype=np.float32)
    if obs.shape[-1] != KITCHEN_D4RL_OBS_DIM:
        raise ValueError(f"D4RL kitchen observation has {obs.shape[-1]} dims, expected {KITCHEN_D4RL_OBS_DIM}")
    robot = obs[..., :KITCHEN_ROBOT_QPOS_DIM]
    objects = obs[..., KITCHEN_ROBOT_QPOS_DIM : KITCHEN_ROBOT_QPOS_DIM + KITCHEN_OBJECT_QPOS_DIM]
    return robot, objects


def kitchen_from_gymnasium(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(state, environment_state) from FrankaKitchen-v1's 59-dim ``observation`` (batch dims allowed)."""
    obs = np.asarray(obs, dtype=np.float32)
    if obs.shape[-1] != KITCHEN_GYMNASIUM_OBS_DIM:
        raise ValueError(
            f"FrankaKitchen-v1 observation has {obs.shape[-1]} dims, expected {KITCHEN_GYMNASIUM_OBS_DIM}"
        )
    robot = obs[..., :KITCHEN_ROBOT_QPOS_DIM]
    start = 2 * KITCHEN_ROBOT_QPOS_DIM
    objects = obs[..., start : start + KITCHEN_OBJECT_QPOS_DIM]
    return robot, objects


# ----------------------------------------------------------------------------------------------
# Dict observations (PointMaze, any Minari dataset)
# ----------------------------------------------------------------------------------------------
GOAL_KEYS: tuple[str, ...] = ("achieved_goal", "desired_goal")
POINTMAZE_ACTION_DIM = 2


def dict_observation_keys(keys) -> tuple[list[str], list[str]]:
    """(keys of ``observation.state``, keys of ``observation.environment_state``), in concatenation order, of a
    Dict observation with entries ``keys`` (the rule in the module docstring)."""
    keys = list(keys)
    if "observation" not in keys:
        return sorted(keys), []
    rest = [k for k in GOAL_KEYS if k in keys] + sorted(k for k in keys if k != "observation" and k not in GOAL_KEYS)
    return ["observation"], rest


def flatten_dict_observation(obs: Mapping[str, np.ndarray],
                             batch_dims: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """(state, environment_state or None) of a Dict observation; ``batch_dims`` leading dims are kept (1 for the
    (T, ...) arrays of a recorded episode)."""
    state_keys, env_keys = dict_observation_keys(obs)

    def cat(keys):
        parts = [np.asarray(obs[k], dtype=np.float32) for k in keys]
        return np.concatenate([p.reshape(*p.shape[:batch_dims], -1) for p in parts], axis=-1)

    return cat(state_keys), (cat(env_keys) if env_keys else None)


def pointmaze_observation(obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(state (4,), environment_state (4,)) of one PointMaze observation dict."""
    state, env_state = flatten_dict_observation(obs)
    if state.shape != (4,) or env_state is None or env_state.shape != (4,):
        raise ValueError(f"PointMaze observation must have observation (4,), achieved_goal (2,) and desired_goal (2,); "
                         f"got { {k: np.shape(v) for k, v in obs.items()} }")
    return state, env_state


# ----------------------------------------------------------------------------------------------
# LeRobot feature specs
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """Shapes of one suite's frames; turns into a LeRobotDataset ``features`` dict."""

    state_dim: int
    action_dim: int
    environment_state_dim: int | None = None
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (84, 84)  # (height, width)
    has_success: bool = True
    #: the one camera is ``observation.image`` (an env whose ``pixels`` is one array) instead of
    #: ``observation.images.<camera>``
    single_image: bool = False

    def image_key(self, camera: str) -> str:
        return OBS_IMAGE if self.single_image else f"{OBS_IMAGES}.{camera}"

    def features(self) -> dict[str, dict]:
        feats: dict[str, dict] = {
            OBS_STATE: {"dtype": "float32", "shape": (self.state_dim,), "names": None},
        }
        if self.environment_state_dim is not None:
            feats[OBS_ENV_STATE] = {
                "dtype": "float32",
                "shape": (self.environment_state_dim,),
                "names": None,
            }
        if self.single_image and len(self.cameras) != 1:
            raise ValueError(f"a single_image layout has exactly one camera, got {self.cameras}")
        for cam in self.cameras:
            feats[self.image_key(cam)] = {
                "dtype": "video",
                "shape": (*self.image_size, 3),
                "names": ["height", "width", "channels"],
            }
        feats[ACTION] = {"dtype": "float32", "shape": (self.action_dim,), "names": None}
        feats[REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
        feats[DONE] = {"dtype": "bool", "shape": (1,), "names": None}
        if self.has_success:
            feats[SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
        return feats


def robosuite_layout(task: str, cameras: tuple[str, ...] = (), image_size: tuple[int, int] = (84, 84)) -> Layout:
    if task not in ROBOSUITE_OBJECT_DIMS:
        raise ValueError(f"unknown RoboSuite task '{task}'; supported: {sorted(ROBOSUITE_OBJECT_DIMS)}")
    return Layout(
        state_dim=sum(ROBOSUITE_STATE_DIMS),
        action_dim=ROBOSUITE_ACTION_DIM,
        environment_state_dim=ROBOSUITE_OBJECT_DIMS[task],
        cameras=tuple(cameras),
        image_size=image_size,
    )


def adroit_layout(env: str) -> Layout:
    if env not in ADROIT_OBS_DIMS:
        raise ValueError(f"unknown Adroit env '{env}'; supported: {sorted(ADROIT_OBS_DIMS)}")
    return Layout(state_dim=ADROIT_OBS_DIMS[env], action_dim=ADROIT_ACTION_DIMS[env])


def pointmaze_layout() -> Layout:
    return Layout(state_dim=4, action_dim=POINTMAZE_ACTION_DIM, environment_state_dim=4)


METAWORLD_STATE_DIM = 4  # LeRobot's MetaworldEnv agent_pos: the first 4 entries of MetaWorld's 39-dim observation
METAWORLD_ACTION_DIM = 4
METAWORLD_CAMERA = "corner2"  # LeRobot's MetaworldEnv default


def metaworld_layout(image_size: tuple[int, int] = (128, 128)) -> Layout:
    return Layout(state_dim=METAWORLD_STATE_DIM, action_dim=METAWORLD_ACTION_DIM, cameras=(METAWORLD_CAMERA,),
                  image_size=tuple(image_size), single_image=True)


def kitchen_layout() -> Layout:
    return Layout(
        state_dim=KITCHEN_ROBOT_QPOS_DIM,
        action_dim=KITCHEN_ACTION_DIM,
        environment_state_dim=KITCHEN_OBJECT_QPOS_DIM,
    )
