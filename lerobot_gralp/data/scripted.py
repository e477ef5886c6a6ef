"""Scripted experts for RoboSuite Lift and PickPlaceCan (Panda, OSC_POSE delta actions).

Each expert is a phase state machine over privileged simulator state (object pose from the RoboSuite
observation dict, bin geometry from the env) with proportional control of the end effector:

* position: ``action[:3] = clip(POS_GAIN * (target - eef_pos))``, where an action of 1 asks OSC_POSE for a
  5 cm step;
* orientation: a small axis-angle term that keeps the gripper pointing down at the yaw it started with;
* gripper: -1 open, +1 close.

Lift: above the cube -> descend -> close -> lift. PickPlaceCan: above the can -> descend -> close -> lift
to a carrying height -> carry over the target bin quadrant -> lower -> open -> retreat upwards (success
needs the gripper away from the can).

Experts read the *raw* RoboSuite observation of the gym env (``RobosuiteGymEnv.raw_observation``), which is
computed from the same state as the policy observation, and act through the same env wrapper as the
policies they teach. ``noise`` adds Gaussian noise to the 6 arm dimensions (the "mixed quality" data).

``varied=True`` makes demonstrations that look like several human operators rather than one script
(``gralp-collect --varied``): each episode draws a :class:`Style` from the expert's random stream,

* a strategy: ``top`` (straight above the object, grasp at the starting heading, as the clean script) or
  ``side`` (first to a waypoint 8-10 cm beside the object, to its left or right, then above it, and grasp with
  the gripper turned a quarter turn), so at the same state the data hold distinct, multi-modal actions;
* a speed (the position gain scaled by 0.5-1.0) and a hover height;
* short pauses: with probability 3% per step (``pause_prob``; ``gralp-collect --pause-prob``) the arm holds
  still for 3-8 steps (gripper unchanged).

``early_close=N`` makes the first N grasp attempts of every episode flawed (``gralp-collect --early-close``):
the descent stops ``EARLY_CLOSE`` (5 cm) above its grasp target, the gripper closes there on nothing, and the
expert's own retry (the object is not in the gripper: back above it) then grasps as the clean script does. So
every episode succeeds, late, and at the state where a flawed attempt closes, the data hold both the flawed
action and the clean one (the retry's descent passes close to that state): behaviour whose failure is the action's,
not the noise's, and which no filter on whole episodes removes.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

POS_GAIN = 10.0  # action per metre of position error (1.0 = a 5 cm OSC step)
ROT_GAIN = 2.0  # action per radian of orientation error (1.0 = a 0.5 rad OSC step)
OPEN, CLOSE = -1.0, 1.0
ALIGN_XY = 0.015  # horizontal gripper-object offset good enough to start descending
REALIGN_XY = 0.04  # offset during the descent that sends the gripper back up to realign
EARLY_CLOSE = 0.05  # a flawed attempt closes this far above its grasp target (``early_close``)


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotvec(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-8:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-8:  # angle ~ pi: any axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(rot) + 1.0) / 2.0, 0.0, None))
        norm = np.linalg.norm(axis)
    return axis / norm * angle


def _down_at_yaw(yaw: float) -> np.ndarray:
    """Gripper pointing straight down (z axis = -world z) with heading ``yaw`` of its x axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class Style:
    """How one demonstration moves (``varied`` experts draw one per episode; the default is the clean script)."""

    strategy: str = "top"  # "top": straight above the object; "side": via a waypoint beside it, gripper turned
    speed: float = 1.0  # scale of the position gain
    hover: float | None = None  # height above the object before descending (None: the expert's HOVER)
    via_y: float = 0.0  # "side": the waypoint's offset from the object along world y (m)
    yaw_offset: float = 0.0  # grasp heading relative to the starting heading (rad)
    pause_prob: float = 0.0  # chance per step of starting a pause
    pause_steps: tuple[int, int] = (3, 8)  # length of a pause, inclusive range

    def to_dict(self) -> dict:
        return asdict(self)


#: a varied style's chance per step of starting a pause
PAUSE_PROB = 0.03


def draw_style(rng: np.random.Generator, hover_range: tuple[float, float], pause_prob: float = PAUSE_PROB) -> Style:
    """A varied demonstration's style (see the module docstring), from ``rng`` only. ``pause_prob`` draws
    nothing from ``rng`` here, so the same stream gives the same strategy, speed and hover at any value."""
    strategy = "side" if rng.random() < 0.5 else "top"
    speed = float(rng.uniform(0.5, 1.0))
    hover = float(rng.uniform(*hover_range))
    if strategy == "top":
        return Style("top", speed, hover, pause_prob=pause_prob)
    via_y = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.08, 0.10))
    return Style("side", speed, hover, via_y=via_y, yaw_offset=np.pi / 2, pause_prob=pause_prob)


class ScriptedExpert(abc.ABC):
    """A phase state machine; :meth:`act` maps (raw RoboSuite obs, RoboSuite env) to a 7-dim action."""

    #: phases in order; the expert moves through them monotonically
    phases: tuple[str, ...] = ()
    #: height above the object before descending, and the range a varied style draws it from
    HOVER: float = 0.08
    HOVER_RANGE: tuple[float, float] = (0.06, 0.12)
    #: the object position key in the raw RoboSuite observation
    OBJECT_KEY: str = ""
    #: height of the grasp target above the object's centre
    GRASP_DEPTH: float = 0.0

    def __init__(self, noise: float = 0.0, rng: np.random.Generator | None = None, varied: bool = False,
                 pause_prob: float = PAUSE_PROB, early_close: int = 0):
        self.noise = float(noise)
        self.varied = bool(varied)
        self.pause_prob = float(pause_prob)
        self.early_close = int(early_close)
        self.reset(rng if rng is not None else np.random.default_rng())

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Start an episode. A varied expert draws its style from ``rng`` (a new episode's stream); without
        one it keeps the style it has (``run_episode`` resets an expert the collector has just reset)."""
        if rng is not None:
            self.rng = rng
            self.style = draw_style(self.rng, self.HOVER_RANGE, self.pause_prob) if self.varied else Style()
        self.hover = self.HOVER if self.style.hover is None else self.style.hover
        self.phase = "via" if self.style.strategy == "side" else self.phases[0]
        self._phase_steps = 0
        self._pause_left = 0
        self._last_gripper = OPEN
        self._target_rot: np.ndarray | None = None
        self._via: np.ndarray | None = None
        self._early_left = self.early_close  # flawed grasp attempts still to make this episode
        self._grasp_at: np.ndarray | None = None  # where a flawed attempt closes (None: at the object)

    def _advance(self, phase: str) -> None:
        self.phase, self._phase_steps = phase, 0

    def _closes_early(self, eef: np.ndarray, target: np.ndarray) -> bool:
        """Whether this descent is a flawed attempt that closes here (``early_close``): once it is ``EARLY_CLOSE``
        above its target, while the episode has flawed attempts left; the grasp then holds this position."""
        if self._early_left > 0 and eef[2] <= target[2] + EARLY_CLOSE:
            self._early_left -= 1
            self._grasp_at = eef.copy()
            return True
        return False

    def _descend_or_grasp(self, obs: Mapping[str, np.ndarray], obj: np.ndarray, eef: np.ndarray) -> np.ndarray:
        """The "descend" and "grasp" phases, the same in every expert: down onto the object with the gripper
        open (back "above" if it has moved off), then 6 steps closing at the object, or where a flawed attempt
        stopped (``early_close``)."""
        target = obj + [0.0, 0.0, self.GRASP_DEPTH]
        if self.phase == "descend":
            if np.linalg.norm(obj[:2] - eef[:2]) > REALIGN_XY:  # pushed the object away: realign
                self._advance("above")
            elif self._closes_early(eef, target) or np.linalg.norm(target - eef) < 0.012 or self._phase_steps > 25:
                self._advance("grasp")
            return self._move(obs, target, OPEN)
        if self._grasp_at is not None:
            target = self._grasp_at
        if self._phase_steps >= 6:
            self._advance("lift")
            self._grasp_at = None
        return self._move(obs, target, CLOSE)

    def _move(self, obs: Mapping[str, np.ndarray], target: np.ndarray, gripper: float) -> np.ndarray:
        eef_pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        rot = _quat_xyzw_to_matrix(obs["robot0_eef_quat"])
        if self._target_rot is None:  # keep the starting heading (+ the style's turn), pointing straight down
            self._target_rot = _down_at_yaw(np.arctan2(rot[1, 0], rot[0, 0]) + self.style.yaw_offset)
        action = np.zeros(7)
        action[:3] = POS_GAIN * self.style.speed * (np.asarray(target, dtype=np.float64) - eef_pos)
        action[3:6] = ROT_GAIN * _rotvec(self._target_rot @ rot.T)
        action[6] = gripper
        return action

    def _via_point(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The "side" strategy's first phase: a waypoint beside the object, above its hover height."""
        obj = np.asarray(obs[self.OBJECT_KEY], dtype=np.float64)
        if self._via is None:
            self._via = obj + [0.0, self.style.via_y, self.hover + 0.04]
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if np.linalg.norm(self._via - eef) < 0.02 or self._phase_steps > 50:
            self._advance(self.phases[0])
        return self._move(obs, self._via, OPEN)

    def act(self, obs: Mapping[str, np.ndarray], env) -> np.ndarray:
        """The next action (float32, clipped to [-1, 1]); ``env`` is the raw RoboSuite env."""
        if self._pause_left == 0 and self.style.pause_prob > 0 and self.rng.random() < self.style.pause_prob:
            self._pause_left = int(self.rng.integers(self.style.pause_steps[0], self.style.pause_steps[1] + 1))
        if self._pause_left > 0:  # hold still; the phase clock does not run
            self._pause_left -= 1
            action = np.zeros(7)
            action[6] = self._last_gripper
        else:
            action = self._via_point(obs) if self.phase == "via" else self._policy(obs, env)
            self._phase_steps += 1
            self._last_gripper = float(action[6])
        if self.noise > 0:
            action[:6] += self.rng.normal(0.0, self.noise, size=6)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    @abc.abstractmethod
    def _policy(self, obs: Mapping[str, np.ndarray], env) -> np.ndarray: ...


class LiftExpert(ScriptedExpert):
    """Lift the cube: above (8 cm) -> descend -> close -> lift 15 cm; back to "above" if the cube is lost."""

    phases = ("above", "descend", "grasp", "lift")
    OBJECT_KEY = "cube_pos"
    HOVER = 0.08
    HOVER_RANGE = (0.06, 0.12)
    GRASP_DEPTH = -0.005  # eef target below the cube centre: fingers around the cube's middle
    LIFT = 0.15
    LOST = 0.04  # eef-cube distance beyond which a grasp has failed

    def _policy(self, obs, env) -> np.ndarray:
        cube = np.asarray(obs["cube_pos"], dtype=np.float64)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        xy_err = np.linalg.norm(cube[:2] - eef[:2])
        if self.phase == "above":
            target = cube + [0.0, 0.0, self.hover]
            if (xy_err < ALIGN_XY and abs(target[2] - eef[2]) < 0.02) or self._phase_steps > 60:
                self._advance("descend")
            return self._move(obs, target, OPEN)
        if self.phase in ("descend", "grasp"):
            return self._descend_or_grasp(obs, cube, eef)
        if np.linalg.norm(cube - eef) > self.LOST:  # missed or dropped: try again
            self._advance("above")
            return self._move(obs, cube + [0.0, 0.0, self.hover], OPEN)
        target = np.array([cube[0], cube[1], env.model.mujoco_arena.table_offset[2] + self.LIFT])
        return self._move(obs, target, CLOSE)


class PickPlaceCanExpert(ScriptedExpert):
    """Pick the can from bin 1 and place it in its quadrant of bin 2, then move the gripper away.

    A can lost on the way (missed grasp, dropped) is picked up again from wherever it lies.
    """

    phases = ("above", "descend", "grasp", "lift", "carry", "lower", "release", "retreat")
    OBJECT_KEY = "Can_pos"
    HOVER = 0.10
    HOVER_RANGE = (0.08, 0.14)
    GRASP_DEPTH = 0.0
    CARRY = 0.20  # carrying height above bin 2's base
    PLACE = 0.10  # release height above bin 2's base
    TOWARDS_ROBOT = 0.045  # aim this much closer to the robot (-x) than the quadrant centre (reach limit)
    LOST = 0.05  # eef-can distance beyond which the can is not in the gripper

    def _target_xy(self, env) -> np.ndarray:
        xy = np.array(env.target_bin_placements[env.object_id][:2], dtype=np.float64)
        xy[0] -= self.TOWARDS_ROBOT
        return xy

    def _policy(self, obs, env) -> np.ndarray:
        can = np.asarray(obs["Can_pos"], dtype=np.float64)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        bin_z = float(env.bin2_pos[2])
        place_xy = self._target_xy(env)
        xy_err = np.linalg.norm(can[:2] - eef[:2])
        holding = np.linalg.norm(can - eef) < self.LOST
        if self.phase in ("lift", "carry", "lower") and not holding:
            self._advance("above")
        if self.phase == "above":
            target = can + [0.0, 0.0, self.hover]
            if (xy_err < ALIGN_XY and abs(target[2] - eef[2]) < 0.02) or self._phase_steps > 60:
                self._advance("descend")
            return self._move(obs, target, OPEN)
        if self.phase in ("descend", "grasp"):
            return self._descend_or_grasp(obs, can, eef)
        if self.phase == "lift":
            if eef[2] > bin_z + self.CARRY - 0.03 or self._phase_steps > 30:
                self._advance("carry")
            return self._move(obs, np.array([eef[0], eef[1], bin_z + self.CARRY]), CLOSE)
        if self.phase == "carry":
            target = np.array([place_xy[0], place_xy[1], bin_z + self.CARRY])
            if np.linalg.norm(target[:2] - eef[:2]) < 0.02 or self._phase_steps > 60:
                self._advance("lower")
            return self._move(obs, target, CLOSE)
        if self.phase == "lower":
            target = np.array([place_xy[0], place_xy[1], bin_z + self.PLACE])
            if abs(target[2] - eef[2]) < 0.015 or self._phase_steps > 20:
                self._advance("release")
            return self._move(obs, target, CLOSE)
        if self.phase == "release":
            if self._phase_steps >= 5:
                self._advance("retreat")
            return self._move(obs, np.array([place_xy[0], place_xy[1], bin_z + self.PLACE]), OPEN)
        return self._move(obs, np.array([place_xy[0], place_xy[1], bin_z + self.CARRY + 0.05]), OPEN)


EXPERTS: dict[str, type[ScriptedExpert]] = {"Lift": LiftExpert, "PickPlaceCan": PickPlaceCanExpert}


def make_expert(task: str, noise: float = 0.0, rng: np.random.Generator | None = None,
                varied: bool = False, pause_prob: float = PAUSE_PROB, early_close: int = 0) -> ScriptedExpert:
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for RoboSuite task '{task}'; available: {sorted(EXPERTS)}")
    return EXPERTS[task](noise=noise, rng=rng, varied=varied, pause_prob=pause_prob, early_close=early_close)


def run_episode(
    env, expert: ScriptedExpert, seed: int | None = None, on_step: Callable[[bool], None] | None = None
) -> dict:
    """Roll ``expert`` out once through a :class:`~lerobot_gralp.envs.robosuite_env.RobosuiteGymEnv`.

    Returns ``observations`` (T env-side obs, the one before each action), ``actions`` (T, 7),
    ``rewards`` (T,), ``successes`` (T,) and ``terminated`` (ended in success before the horizon).
    ``on_step(is_success)`` is called after every step.
    """
    obs, _ = env.reset(seed=seed)
    expert.reset()
    observations, actions, rewards, successes = [], [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action = expert.act(env.raw_observation, env.robosuite_env)
        observations.append(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        successes.append(info["is_success"])
        if on_step is not None:
            on_step(bool(info["is_success"]))
    return {
        "observations": observations,
        "actions": np.stack(actions).astype(np.float32),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "successes": np.asarray(successes, dtype=bool),
        "terminated": bool(terminated),
    }
