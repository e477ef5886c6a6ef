"""Constants of the D4RL Adroit and Kitchen tasks, shared by the converters, the env configs and the scores.

Light to import (no simulator). Every number here comes from a named source:

* Horizons: D4RL ``d4rl/hand_manipulation_suite/__init__.py`` (``MAX_STEPS``: pen 100, door / hammer /
  relocate 200) and ``d4rl/kitchen/__init__.py`` (``max_episode_steps=280``). gymnasium-robotics registers
  every ``AdroitHand*-v1`` with 200 steps; the D4RL horizons are used here so scores compare with D4RL's.
* Success: ``evaluate_success`` of D4RL's ``pen_v0.py`` / ``door_v0.py`` / ``hammer_v0.py`` /
  ``relocate_v0.py``: an episode succeeds when ``goal_achieved`` holds on *more than* 20 steps (pen) or
  25 steps (door, hammer, relocate).
* Reference returns for the normalized score ``100 * (R - random) / (expert - random)``: D4RL
  ``d4rl/infos.py`` (``REF_MIN_SCORE`` / ``REF_MAX_SCORE``, identical for the human / cloned / expert
  datasets of one task), and 0 / 4 subtasks for every kitchen dataset.
* Control rate (dataset fps): Adroit steps the simulation ``frame_skip=5`` times at ``timestep=0.002`` s,
  so one action lasts 0.01 s (100 Hz); FrankaKitchen steps ``frame_skip=40`` x 0.002 s = 0.08 s (12.5 Hz).
  LeRobot stores an integer fps: Kitchen uses 12, which is what gymnasium-robotics itself declares
  (``metadata["render_fps"] = int(round(1 / dt)) = 12``). ``tests/test_d4rl_envs.py`` checks both against
  the live envs' ``dt``.
* Kitchen task sets: D4RL ``d4rl/kitchen/kitchen_envs.py``: ``kitchen-complete`` and ``kitchen-partial``
  use ``KitchenMicrowaveKettleLightSliderV0`` (microwave, kettle, light switch, slide cabinet),
  ``kitchen-mixed`` uses ``KitchenMicrowaveKettleBottomBurnerLightV0`` (microwave, kettle, bottom burner,
  light switch). ``OBS_ELEMENT_INDICES`` / ``OBS_ELEMENT_GOALS`` / ``BONUS_THRESH`` are copied from the
  same file (gymnasium-robotics ``franka_kitchen/kitchen_env.py`` has the same values).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.layout import ADROIT_ACTION_DIMS, ADROIT_OBS_DIMS, ADROIT_TASK_TEXT, KITCHEN_TASK_TEXT

ADROIT_TASKS: tuple[str, ...] = ("pen", "door", "hammer", "relocate")
KITCHEN = "kitchen"
#: every value the converters' ``--env`` accepts
D4RL_ENVS: tuple[str, ...] = (*ADROIT_TASKS, KITCHEN)


@dataclass(frozen=True)
class D4RLTask:
    """One D4RL task: where it lives in gymnasium-robotics and how D4RL scores it."""

    name: str
    suite: str  # "adroit" or "kitchen"
    gym_id: str
    max_episode_steps: int
    fps: int
    ref_min_score: float
    ref_max_score: float
    #: Adroit: success needs ``goal_achieved`` on more than this many steps; None for Kitchen
    success_min_steps: int | None


TASKS: dict[str, D4RLTask] = {
    "pen": D4RLTask("pen", "adroit", "AdroitHandPen-v1", 100, 100, 96.262799, 3076.8331017826877, 20),
    "door": D4RLTask("door", "adroit", "AdroitHandDoor-v1", 200, 100, -56.512833, 2880.5693087298737, 25),
    "hammer": D4RLTask("hammer", "adroit", "AdroitHandHammer-v1", 200, 100, -274.856578, 12794.134825156867, 25),
    "relocate": D4RLTask("relocate", "adroit", "AdroitHandRelocate-v1", 200, 100, -6.425911, 4233.877797728884, 25),
    "kitchen": D4RLTask("kitchen", "kitchen", "FrankaKitchen-v1", 280, 12, 0.0, 4.0, None),
}

#: control period of one env step in seconds (see the module docstring)
CONTROL_DT: dict[str, float] = {"adroit": 5 * 0.002, "kitchen": 40 * 0.002}


def d4rl_task(name: str) -> D4RLTask:
    """The spec of ``name`` (pen, door, hammer, relocate, kitchen); ValueError naming the choices."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown D4RL env '{name}'; supported: {', '.join(D4RL_ENVS)}") from None


def reference_metadata(name: str) -> dict:
    """What a converted dataset records about its D4RL task in ``meta/gralp.json`` (read back by gralp-eval)."""
    spec = d4rl_task(name)
    return {
        "env": name,
        "suite": spec.suite,
        "gym_id": spec.gym_id,
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "max_episode_steps": spec.max_episode_steps,
        "fps": spec.fps,
        "control_dt": CONTROL_DT[spec.suite],
    }


def adroit_task(name: str) -> D4RLTask:
    if name not in ADROIT_TASKS:
        raise ValueError(f"unknown Adroit task '{name}'; supported: {', '.join(ADROIT_TASKS)}")
    return TASKS[name]


def adroit_dims(name: str) -> tuple[int, int]:
    """(observation dim, action dim) of an Adroit task."""
    adroit_task(name)
    return ADROIT_OBS_DIMS[name], ADROIT_ACTION_DIMS[name]


def adroit_task_text(name: str) -> str:
    return ADROIT_TASK_TEXT[adroit_task(name).name]


# ----------------------------------------------------------------------------------------------
# Kitchen
# ----------------------------------------------------------------------------------------------
#: index into the 30-dim [robot qpos (9), object qpos (21)] vector -> the elements of one subtask
KITCHEN_OBS_ELEMENT_INDICES: dict[str, np.ndarray] = {
    "bottom burner": np.array([11, 12]),
    "top burner": np.array([15, 16]),
    "light switch": np.array([17, 18]),
    "slide cabinet": np.array([19]),
    "hinge cabinet": np.array([20, 21]),
    "microwave": np.array([22]),
    "kettle": np.array([23, 24, 25, 26, 27, 28, 29]),
}
KITCHEN_OBS_ELEMENT_GOALS: dict[str, np.ndarray] = {
    "bottom burner": np.array([-0.88, -0.01]),
    "top burner": np.array([-0.92, -0.01]),
    "light switch": np.array([-0.69, -0.05]),
    "slide cabinet": np.array([0.37]),
    "hinge cabinet": np.array([0.0, 1.45]),
    "microwave": np.array([-0.75]),
    "kettle": np.array([-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06]),
}
KITCHEN_BONUS_THRESH = 0.3
KITCHEN_GOAL_DIM = 30

#: ``--env.task`` of the kitchen env -> its D4RL subtask set, in D4RL's ``TASK_ELEMENTS`` order
KITCHEN_TASK_SETS: dict[str, tuple[str, ...]] = {
    "complete": ("microwave", "kettle", "light switch", "slide cabinet"),
    "partial": ("microwave", "kettle", "light switch", "slide cabinet"),
    "mixed": ("microwave", "kettle", "bottom burner", "light switch"),
}
KITCHEN_DEFAULT_TASKS: tuple[str, ...] = KITCHEN_TASK_SETS["complete"]


#: D4RL ``KitchenV0.robot_noise_ratio`` ("10% as per robot_config specs"), applied to robot and objects
D4RL_KITCHEN_NOISE_RATIO = 0.1
#: gymnasium-robotics FrankaKitchen-v1's defaults (robot, object), with which Minari's kitchen datasets were made
GYMNASIUM_KITCHEN_NOISE_RATIOS = (0.01, 0.0005)


def kitchen_noise_ratios(observation_noise: bool, robot: float | None = None,
                         obj: float | None = None) -> tuple[float, float]:
    """(robot, object) observation-noise ratios of the kitchen env: 0 without ``observation_noise``, else the
    given ratios, each defaulting to D4RL's 0.1. The object ratio scales D4RL's per-joint amplitudes."""
    if not observation_noise:
        return 0.0, 0.0
    robot = D4RL_KITCHEN_NOISE_RATIO if robot is None else float(robot)
    obj = D4RL_KITCHEN_NOISE_RATIO if obj is None else float(obj)
    if robot < 0 or obj < 0:
        raise ValueError(f"kitchen noise ratios must be >= 0, got robot {robot}, object {obj}")
    return robot, obj



def kitchen_tasks(task: str) -> tuple[str, ...]:
    """The subtasks of the kitchen env ``task`` (complete, partial, mixed)."""
    try:
        return KITCHEN_TASK_SETS[task]
    except KeyError:
        raise ValueError(
            f"unknown kitchen task '{task}'; supported: {', '.join(KITCHEN_TASK_SETS)} "
            "(the D4RL kitchen-complete / -partial / -mixed datasets)"
        ) from None


def kitchen_task_text(tasks: tuple[str, ...] | list[str]) -> str:
    """The ``task`` string of a kitchen episode: the layout's text for the default set, else a list."""
    tasks = tuple(tasks)
    if set(tasks) == set(KITCHEN_DEFAULT_TASKS):
        return KITCHEN_TASK_TEXT
    return "complete the kitchen subtasks: " + ", ".join(tasks)


def kitchen_goal_vector(tasks: tuple[str, ...] | list[str]) -> np.ndarray:
    """D4RL's 30-dim goal block for ``tasks`` (``KitchenBase._get_task_goal``: zeros elsewhere)."""
    goal = np.zeros(KITCHEN_GOAL_DIM)
    for element in tasks:
        goal[KITCHEN_OBS_ELEMENT_INDICES[element]] = KITCHEN_OBS_ELEMENT_GOALS[element]
    return goal


def kitchen_tasks_from_goal(goal: np.ndarray, atol: float = 1e-4) -> tuple[str, ...]:
    """The subtasks whose goal values a D4RL 30-dim goal block holds (D4RL order), () when none do.

    D4RL writes the same goal block, ``_get_task_goal()`` of the dataset's env, on every frame; a
    subtask is part of it when all its elements equal their goal and at least one of them is non-zero.
    """
    goal = np.asarray(goal, dtype=np.float64)
    found = []
    for element, idx in KITCHEN_OBS_ELEMENT_INDICES.items():
        target = KITCHEN_OBS_ELEMENT_GOALS[element]
        if np.allclose(goal[idx], target, atol=atol) and np.any(np.abs(goal[idx]) > atol):
            found.append(element)
    return order_kitchen_tasks(found)


#: D4RL's ``TASK_ELEMENTS`` order (both of D4RL's task sets list their subtasks in this order)
KITCHEN_TASK_ORDER: tuple[str, ...] = (
    "microwave", "kettle", "bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet",
)


def order_kitchen_tasks(tasks) -> tuple[str, ...]:
    """``tasks`` in D4RL order; ValueError for a name that is not a kitchen subtask."""
    unknown = sorted(set(tasks) - set(KITCHEN_TASK_ORDER))
    if unknown:
        raise ValueError(f"unknown kitchen subtasks {unknown}; known: {', '.join(KITCHEN_TASK_ORDER)}")
    return tuple(t for t in KITCHEN_TASK_ORDER if t in set(tasks))


def kitchen_completed(obj_qpos: np.ndarray, tasks) -> list[str]:
    """The subtasks of ``tasks`` that an object-qpos vector (21) completes (D4RL ``_get_reward_n_score``)."""
    done = []
    for element in tasks:
        idx = KITCHEN_OBS_ELEMENT_INDICES[element] - 9  # D4RL: element_idx - len(robot qpos)
        distance = np.linalg.norm(obj_qpos[..., idx] - KITCHEN_OBS_ELEMENT_GOALS[element])
        if distance < KITCHEN_BONUS_THRESH:
            done.append(element)
    return done
