"""RoboSuite plumbing shared by the eval env, the scripted collector and the demo converters.

One place builds the raw RoboSuite env, reads observations from it and turns rollouts into
:class:`~lerobot_gralp.data.writer.Episode` objects, so that the gym env (``lerobot-eval``), the scripted
collector (``gralp-collect robosuite``) and the replay converter (``gralp-convert robosuite``) cannot drift
apart.

Observations are a function of the simulator state
    RoboSuite's ``env.step`` samples its observables *inside* the physics loop, before the last
    integration step, so the returned end-effector pose lags the final simulator state by one physics
    substep (~1 mm at speed). A dataset regenerated from stored states (robomimic's
    ``dataset_states_to_obs``, :mod:`lerobot_gralp.data.robosuite_demo`) cannot reproduce that. So every
    code path here reads observations the way robomimic's replay does: ``sim.forward()`` on the current
    state, then ``env._get_observations(force_update=True)``, with an observation cache
    (:class:`ObservationReader`) that is private to the reader, emptied at the start of each episode and
    carried from frame to frame. (RoboSuite's PickPlace relative features ``Can_to_robot0_eef_*`` read the
    can pose from that cache before refreshing it, i.e. they pair the current gripper pose with the
    previous frame's can pose: RoboSuite's own semantics, kept as is. On the first frame of an episode the
    cache is empty and RoboSuite returns zeros there, which hides where the can is from the relative
    features on exactly the frame that plans the first approach; the reader reads the first frame twice,
    so that its "previous frame" is the frame itself and the relative pose is the current one. The robomimic
    converter writes the same frame 0, where robomimic's ``dataset_states_to_obs`` leaves values cached
    from another state.)

Images
    Camera frames are rendered from the same state with ``sim.render`` (reflections off) and flipped to the
    usual top-row-first convention (MuJoCo/OpenGL returns the bottom row first), ``H x W x 3`` uint8.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .layout import (
    ACTION,
    ENV_AGENT_POS,
    ENV_ENVIRONMENT_STATE,
    ENV_PIXELS,
    OBS_ENV_STATE,
    OBS_IMAGES,
    OBS_STATE,
    ROBOSUITE_ACTION_DIM,
    ROBOSUITE_OBJECT_DIMS,
    ROBOSUITE_TASK_TEXT,
    robosuite_environment_state,
    robosuite_state,
)
from .writer import DataError, Episode, reward_done_success

if TYPE_CHECKING:  # pragma: no cover
    from robosuite.environments.base import MujocoEnv

TASKS: tuple[str, ...] = tuple(ROBOSUITE_OBJECT_DIMS)
DEFAULT_ROBOT = "Panda"
DEFAULT_CONTROLLER = "OSC_POSE"
#: RoboSuite's default control frequency (Hz); also the dataset fps
DEFAULT_CONTROL_FREQ = 20
#: episode length limits: the scripted experts need ~41 (Lift) and ~130 (PickPlaceCan) steps
DEFAULT_HORIZON: dict[str, int] = {"Lift": 200, "PickPlaceCan": 400}
DEFAULT_CAMERA = "agentview"
DEFAULT_IMAGE_SIZE: tuple[int, int] = (84, 84)  # (height, width)
#: seed of NumPy's global RNG while RoboSuite builds a model (see make_env)
MODEL_SEED = 0


def check_task(task: str) -> str:
    """``task`` if it is a supported RoboSuite task, else a :class:`DataError` (a ValueError) listing them."""
    if task not in TASKS:
        raise DataError(f"unknown RoboSuite task '{task}'; supported: {list(TASKS)}")
    return task


def default_horizon(task: str) -> int:
    return DEFAULT_HORIZON[check_task(task)]


def task_text(task: str) -> str:
    """The natural-language task string of the shared layout."""
    return ROBOSUITE_TASK_TEXT[check_task(task)]


def controller_configs(controller: str = DEFAULT_CONTROLLER, robot: str = DEFAULT_ROBOT) -> dict:
    """RoboSuite 1.5 composite controller config driving the arm with part controller ``controller``.

    ``controller`` is a RoboSuite part controller name (``OSC_POSE``...) or a composite controller name /
    json path (``BASIC``...), as ``collect_human_demonstrations.py --controller`` takes it.
    """
    from lerobot_gralp.envs.rendering import ensure_mujoco_gl

    ensure_mujoco_gl()
    from robosuite.controllers import (
        ALL_PART_CONTROLLERS,
        load_composite_controller_config,
        load_part_controller_config,
    )
    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

    if controller in ALL_PART_CONTROLLERS:
        part = load_part_controller_config(default_controller=controller)
        return refactor_composite_controller_config(part, robot, ["right"])
    return load_composite_controller_config(controller=controller, robot=robot)


#: the arm-controller settings that change what a stored action means, compared with the eval env's
CONTROLLER_KEYS = ("type", "input_type", "input_ref_frame", "input_max", "input_min", "output_max", "output_min",
                   "kp", "damping_ratio", "impedance_mode", "uncouple_pos_ori")


def arm_controller(config: dict) -> dict:
    """The arm part of a RoboSuite controller config: RoboSuite 1.5's composite ``{"body_parts": {"right":
    ...}}`` or the flat part config of RoboSuite <= 1.4 / robomimic (its ``control_delta`` read as
    ``input_type``)."""
    parts = config.get("body_parts") if isinstance(config, dict) else None
    part = dict((parts.get("right") or next(iter(parts.values()), {})) if parts else (config or {}))
    if "control_delta" in part and "input_type" not in part:
        part["input_type"] = "delta" if part["control_delta"] else "absolute"
    return part


def arm_settings(controller_config: dict | None) -> dict:
    """The :data:`CONTROLLER_KEYS` of a controller config's arm part (what ``meta/gralp.json`` records as
    ``arm_controller``); {} for no config."""
    arm = arm_controller(controller_config) if controller_config else {}
    return {key: arm[key] for key in CONTROLLER_KEYS if key in arm}


def controller_differences(data_arm: dict, data_freq: int | None, *, controller: str = DEFAULT_CONTROLLER,
                           robot: str = DEFAULT_ROBOT, control_freq: int = DEFAULT_CONTROL_FREQ) -> dict:
    """Where a dataset's arm controller (:func:`arm_settings`) and control rate differ from an eval env's
    (``--env.controller``, ``--env.robot``, ``--env.fps``; RoboSuite 1.5's gains for that controller):
    ``{setting: [dataset's, eval env's]}``, {} when they agree. Settings the dataset does not record are not
    compared."""
    diffs: dict = {}
    if data_freq is not None and data_freq != control_freq:
        diffs["control_freq"] = [data_freq, control_freq]
    env = arm_settings(controller_configs(controller, robot)) if data_arm else {}
    for key in CONTROLLER_KEYS:
        if key in data_arm and data_arm[key] != env.get(key):
            diffs[f"controller.{key}"] = [data_arm[key], env.get(key)]
    return diffs


def mismatch_warning(where, key: str, got, want) -> str:
    """The warning for one :func:`controller_differences` entry, with the flag that would fix it."""
    hint = {"control_freq": f" (evaluate with --env.fps={got})",
            "controller.type": f" (evaluate with --env.controller={got})"}.get(key, "")
    return (f"{where}: the dataset's {key} is {got!r}, the robosuite eval env's is {want!r}{hint}: actions may "
            "mean something else at evaluation")


def eval_env_mismatch(controller_config: dict | None, control_freq: int, *, file) -> dict:
    """Where a dataset's controller and control rate differ from the eval env's defaults (``--env.type=robosuite``:
    ``OSC_POSE`` at 20 Hz, RoboSuite 1.5's default gains): ``{setting: [dataset's, eval env's]}``, each
    difference also logged as a warning naming both values ({} when they agree)."""
    diffs = controller_differences(arm_settings(controller_config), control_freq)
    for key, (got, want) in diffs.items():
        logging.getLogger(__name__).warning(mismatch_warning(file, key, got, want))
    return diffs


def make_env(
    task: str,
    *,
    robot: str = DEFAULT_ROBOT,
    controller: str = DEFAULT_CONTROLLER,
    controller_config: dict | None = None,
    horizon: int | None = None,
    control_freq: int = DEFAULT_CONTROL_FREQ,
    dense_reward: bool = False,
    offscreen: bool = False,
    model_seed: int | None = MODEL_SEED,
) -> MujocoEnv:
    """A raw RoboSuite env for ``task`` with the project's settings.

    The episode limit is enforced by the callers (``ignore_done=True``), the sparse task reward is 1.0 on
    success (``reward_shaping=False``; ``dense_reward=True`` gives RoboSuite's staged shaping, still 1.0 on
    success), resets are soft (``hard_reset=False``, ~2 ms instead of ~200 ms), and RoboSuite's own camera
    observables are off: images are rendered by :class:`ObservationReader` (``offscreen=True`` creates the
    offscreen render context it needs).

    RoboSuite samples some model parameters (Lift's cube size) from NumPy's global RNG when it builds the
    model; with soft resets the model is built once per env. It is built with the global RNG seeded to
    ``model_seed`` (and the caller's RNG state restored), so every env gets the same model and seeded
    resets are reproducible across processes and batch sizes (None: use the current global RNG).
    """
    from lerobot_gralp.envs.rendering import ensure_mujoco_gl

    check_task(task)
    ensure_mujoco_gl()
    import robosuite

    config = controller_config if controller_config is not None else controller_configs(controller, robot)
    outer = np.random.get_state()
    if model_seed is not None:
        np.random.seed(model_seed)
    try:
        env = robosuite.make(
            task,
            robots=robot,
            controller_configs=config,
            has_renderer=False,
            has_offscreen_renderer=offscreen,
            use_camera_obs=False,
            use_object_obs=True,
            ignore_done=True,
            hard_reset=False,
            horizon=horizon if horizon is not None else default_horizon(task),
            control_freq=control_freq,
            reward_shaping=dense_reward,
            reward_scale=1.0,
        )
    finally:
        np.random.set_state(outer)
    if env.action_dim != ROBOSUITE_ACTION_DIM:
        dim = env.action_dim
        env.close()
        raise DataError(
            f"robot '{robot}' with controller '{controller}' has a {dim}-dim action; the shared layout needs "
            f"{ROBOSUITE_ACTION_DIM} (delta position 3, delta rotation 3, gripper 1: use OSC_POSE)"
        )
    return env


def env_info_json(task: str, robot: str, config: dict, control_freq: int) -> str:
    """``data.attrs['env_info']`` of a robosuite ``demo.hdf5``.

    The keys of ``collect_human_demonstrations.py`` (``env_name``, ``robots``, ``controller_configs``)
    plus ``control_freq``, so ``robosuite.make(**env_info)`` rebuilds the env at the recorded rate.
    """
    return json.dumps({"env_name": task, "robots": robot, "controller_configs": config, "control_freq": control_freq})


def upright(image: np.ndarray) -> np.ndarray:
    """A ``sim.render`` frame (bottom row first) as a top-row-first uint8 image."""
    return np.ascontiguousarray(image[::-1], dtype=np.uint8)


def render_camera(env: MujocoEnv, camera: str, height: int, width: int) -> np.ndarray:
    """An ``H x W x 3`` uint8 frame of ``camera`` at the current simulator state (needs ``offscreen=True``).

    Reflections are switched off: that halves the cost of software (llvmpipe) rendering, and every code
    path renders through here, so dataset frames and eval frames look the same.
    """
    import mujoco

    context = env.sim._render_context_offscreen
    if context is None:
        raise RuntimeError("the RoboSuite env has no offscreen render context; build it with offscreen=True")
    context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return upright(env.sim.render(width=width, height=height, camera_name=camera))


class ObservationReader:
    """Reads layout observations from a RoboSuite env's current simulator state.

    Call :meth:`reset` at the start of every episode and :meth:`read` on every frame, in order (the cache
    carries the previous frame's values exactly as RoboSuite's own replay does; see the module docstring).
    """

    def __init__(self, cameras: Sequence[str] = (), image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE):
        self.cameras = tuple(cameras)
        self.image_size = tuple(image_size)
        self._cache: dict[str, Any] = {}

    def reset(self) -> None:
        self._cache = {}

    def read_raw(self, env: MujocoEnv) -> dict[str, np.ndarray]:
        """RoboSuite's full observation dict (``robot0_eef_pos``, ``object-state``...) for the current state.

        The first read of an episode fills the empty cache first (a read of the same state), so that
        cache-lagged features (``Can_to_robot0_eef_*``) are those of the current poses instead of zeros."""
        env.sim.forward()
        live_cache = env._obs_cache
        env._obs_cache = self._cache
        try:
            if not self._cache:
                env._get_observations(force_update=True)
            return dict(env._get_observations(force_update=True))
        finally:
            env._obs_cache = live_cache

    def read(self, env: MujocoEnv) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """(raw RoboSuite observation, env-side layout observation ``{agent_pos, environment_state[, pixels]}``)."""
        raw = self.read_raw(env)
        pixels = {cam: render_camera(env, cam, *self.image_size) for cam in self.cameras}
        return raw, env_observation(raw, pixels)


def env_observation(raw: Mapping[str, np.ndarray], pixels: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
    """The env-side observation dict (``lerobot.envs.utils.preprocess_observation`` keys) of one frame."""
    obs: dict[str, Any] = {
        ENV_AGENT_POS: robosuite_state(raw),
        ENV_ENVIRONMENT_STATE: robosuite_environment_state(raw),
    }
    if pixels:
        obs[ENV_PIXELS] = {cam: np.asarray(img, dtype=np.uint8) for cam, img in pixels.items()}
    return obs


def stack_observations(observations: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Env-side observations of an episode -> LeRobot feature arrays (``observation.*``), shape (T, ...)."""
    frames = {
        OBS_STATE: np.stack([o[ENV_AGENT_POS] for o in observations]).astype(np.float32),
        OBS_ENV_STATE: np.stack([o[ENV_ENVIRONMENT_STATE] for o in observations]).astype(np.float32),
    }
    cameras = observations[0].get(ENV_PIXELS, {}) if observations else {}
    for cam in cameras:
        frames[f"{OBS_IMAGES}.{cam}"] = np.stack([o[ENV_PIXELS][cam] for o in observations]).astype(np.uint8)
    return frames


def build_episode(
    observations: Sequence[Mapping[str, Any]],
    actions: np.ndarray,
    rewards: np.ndarray,
    successes: np.ndarray,
    *,
    terminal: bool,
    task: str,
    source_id: int | str | None = None,
) -> Episode:
    """One :class:`Episode` in the shared layout.

    Frame ``t`` holds the observation before ``actions[t]``, and ``next.reward`` / ``next.success`` of the
    state it led to; ``next.done`` is True on the last frame when the episode ended in success
    (``terminal``), False when it hit the horizon.
    """
    frames = stack_observations(observations)
    frames[ACTION] = np.asarray(actions, dtype=np.float32).reshape(len(actions), -1)
    frames.update(reward_done_success(rewards, terminal_at_end=terminal, success=successes))
    return Episode(frames=frames, task=task, source_id=source_id)


def first_success(successes: Sequence[bool] | np.ndarray) -> int | None:
    """Index of the first True in ``successes`` (None when there is none)."""
    hits = np.flatnonzero(np.asarray(successes, dtype=bool))
    return int(hits[0]) if len(hits) else None


# ----------------------------------------------------------------------------------------------
# HDF5 input (robosuite demo.hdf5, robomimic): every failure is a DataError naming file, key, episode
# ----------------------------------------------------------------------------------------------
def open_hdf5(path: str | os.PathLike):
    """``h5py.File(path, "r")``, or a :class:`DataError` for a missing, truncated or corrupt file."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DataError("no such file", file=path)
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"cannot open as HDF5 (truncated or corrupt file?): {e}", file=path) from e


def hdf5_group(parent, key: str, *, file, episode=None):
    """The sub-group ``parent[key]``, or a :class:`DataError`."""
    import h5py

    node = _hdf5_get(parent, key, file=file, episode=episode)
    if not isinstance(node, h5py.Group):
        raise DataError(f"expected a group, found a {type(node).__name__}", file=file, key=_name(parent, key),
                        episode=episode)
    return node


def read_array(
    parent,
    key: str,
    *,
    file,
    episode=None,
    ndim: int | None = None,
    width: int | None = None,
    finite: bool = True,
) -> np.ndarray:
    """Read dataset ``parent[key]`` fully and check it.

    ``ndim``: required number of dimensions; ``width``: required size of the last dimension (for 2-D
    arrays); ``finite``: reject NaN/inf. Each failure is its own :class:`DataError`.
    """
    import h5py

    name = _name(parent, key)
    node = _hdf5_get(parent, key, file=file, episode=episode)
    if not isinstance(node, h5py.Dataset):
        raise DataError(f"expected an array, found a {type(node).__name__}", file=file, key=name, episode=episode)
    try:
        arr = node[()]
    except (OSError, RuntimeError, KeyError) as e:
        raise DataError(f"cannot read the array (truncated or corrupt file?): {e}", file=file, key=name,
                        episode=episode) from e
    arr = np.asarray(arr)
    if ndim is not None and arr.ndim != ndim:
        raise DataError(f"expected a {ndim}-D array, got shape {arr.shape}", file=file, key=name, episode=episode)
    if width is not None and (arr.ndim < 2 or arr.shape[-1] != width):
        raise DataError(f"wrong dimension: expected {width} values per frame, got shape {arr.shape}", file=file,
                        key=name, episode=episode)
    if finite and arr.size and np.issubdtype(arr.dtype, np.number):
        bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1) if arr.ndim else ~np.isfinite(arr)
        if np.any(bad):
            rows = np.flatnonzero(bad)[:5].tolist() if arr.ndim else []
            raise DataError(f"non-finite values (NaN/inf) at frames {rows}", file=file, key=name, episode=episode)
    return arr


def read_attr(node, key: str, *, file, episode=None, json_value: bool = False):
    """Attribute ``node.attrs[key]`` (decoded to str; parsed when ``json_value``), or a :class:`DataError`."""
    where = f"{node.name.rstrip('/')}.attrs['{key}']" if node.name != "/" else f"attrs['{key}']"
    try:
        value = node.attrs[key]
    except KeyError:
        raise DataError("missing required attribute", file=file, key=where, episode=episode) from None
    except OSError as e:
        raise DataError(f"cannot read the attribute (corrupt file?): {e}", file=file, key=where, episode=episode) from e
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if json_value:
        try:
            return json.loads(value)
        except (TypeError, ValueError) as e:
            raise DataError(f"not valid JSON: {e}", file=file, key=where, episode=episode) from e
    return value


def demo_names(names, *, file, key: str = "data") -> list[str]:
    """``demo_<i>`` names sorted by ``int(name[5:])`` (robomimic's order), or a :class:`DataError`."""
    demos = [n.decode("utf-8") if isinstance(n, bytes) else str(n) for n in names]
    bad = [n for n in demos if not (n.startswith("demo_") and n[5:].isdigit())]
    if bad:
        raise DataError(f"unexpected entries {bad[:5]} (expected demo_<int>)", file=file, key=key)
    if not demos:
        raise DataError("no demos (empty episode list)", file=file, key=key)
    return sorted(demos, key=lambda n: int(n[5:]))


def _name(parent, key: str) -> str:
    base = parent.name.strip("/")
    return f"{base}/{key}" if base else key


def _hdf5_get(parent, key: str, *, file, episode=None):
    try:
        return parent[key]
    except KeyError:
        raise DataError("missing required key", file=file, key=_name(parent, key), episode=episode) from None
    except OSError as e:
        raise DataError(f"cannot read (truncated or corrupt file?): {e}", file=file, key=_name(parent, key),
                        episode=episode) from e
