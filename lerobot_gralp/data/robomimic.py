"""``gralp-convert robomimic LOW_DIM.hdf5``: a robomimic (0.3) low-dim dataset -> LeRobotDataset.

    gralp-convert robomimic low_dim.hdf5 --repo-id local/can --root OUT [--filter-key train] [--task TEXT]
        [--keep-after-success]

Input layout (robomimic ``dataset_states_to_obs.py`` / ``EnvRobosuite``): ``data`` attrs ``total`` and
``env_args`` (JSON: ``env_name``, ``type`` (1 = RoboSuite), ``env_kwargs`` with ``control_freq``, default
20, and ``reward_scale``, default 1); groups ``data/demo_<i>`` with datasets ``actions`` (T x 7), ``rewards``
(T,), ``dones`` (T,), ``states`` and ``obs/<key>``; filter keys ``mask/<name>`` = byte strings of demo names.
Demos are sorted by ``int(name[5:])``, as robomimic does.

Mapping (the shared layout, :mod:`lerobot_gralp.data.layout`): ``observation.state`` = ``obs/robot0_eef_pos``
+ ``obs/robot0_eef_quat`` + ``obs/robot0_gripper_qpos``; ``observation.environment_state`` = ``obs/object``
(RoboSuite's ``object-state``); ``action`` = ``actions``; ``next.reward`` = ``rewards`` (the file's own
reward). ``next.success`` is the RoboSuite task reward's success level: ``rewards >= reward_scale`` (RoboSuite
gives exactly ``reward_scale`` on success, sparse or shaped, and less otherwise). Episodes end at the first
success (``next.done`` True), as the eval env terminates there; ``--keep-after-success`` keeps every frame
(then ``next.done`` is True on the last frame when it is a success frame).

PickPlaceCan's ``object`` from RoboSuite < 1.5 (``env_args['env_version']``; robomimic's released datasets) is
``[Can_pos, Can_quat, Can_to_robot0_eef_pos, _quat]``; RoboSuite 1.5, which the eval env runs, orders it
``[Can_to_robot0_eef_pos, _quat, Can_pos, Can_quat]`` and pairs the current gripper pose with the previous
frame's can pose (on frame 0, the current one). Such files are converted to the 1.5 layout and semantics
(:func:`can_object_state_as_robosuite15`, recorded as ``object_layout`` in ``meta/gralp.json``); a
PickPlaceCan file without ``env_version`` is refused.

Frame 0 of PickPlaceCan (1.5 files): ``Can_to_robot0_eef_pos`` / ``_quat`` (``object`` dims 0-6) are computed by
RoboSuite from its observation cache, which RoboSuite's own ``reset`` starts empty (zeros there) and robomimic's
``dataset_states_to_obs`` leaves filled from the random state it reset to before setting the demo's first state.
The eval env fills the cache from the first frame itself (:class:`~lerobot_gralp.data.robosuite_common.
ObservationReader`), so the converter sets them to the can's pose in the gripper frame of frame 0, from the
stored poses, and lists the demos it changed in ``meta/gralp.json`` (``first_frame_cached_dims_recomputed``).

The dataset's ``controller_configs`` and ``control_freq`` are compared with the ``--env.type=robosuite`` eval
env's (:func:`~lerobot_gralp.data.robosuite_common.eval_env_mismatch`: the arm controller's type, input
mode, gains and limits, the flat config of robomimic's RoboSuite 1.2-1.4 or 1.5's composite one); each
difference is a warning naming both values and is recorded in ``meta/gralp.json`` (``eval_env_mismatch``).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import robosuite_common as rc
from .layout import (
    ACTION,
    OBS_ENV_STATE,
    OBS_STATE,
    ROBOMIMIC_OBJECT_KEY,
    ROBOSUITE_ACTION_DIM,
    ROBOSUITE_CACHED_OBJECT_DIMS,
    ROBOSUITE_OBJECT_DIMS,
    ROBOSUITE_STATE_DIMS,
    ROBOSUITE_STATE_KEYS,
    robosuite_environment_state,
    robosuite_layout,
    robosuite_state,
)
from .writer import DataError, DatasetSummary, Episode, check_target, reward_done_success, write_lerobot_dataset

ROBOSUITE_ENV_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="LOW_DIM.hdf5", help="robomimic low-dim hdf5")
    parser.add_argument("--filter-key", default=None, help="convert only the demos of mask/<KEY> (e.g. train)")
    parser.add_argument("--task", default=None, help="task string stored with every frame (default per env)")
    parser.add_argument("--keep-after-success", action="store_true",
                        help="keep the frames after the first success (default: the episode ends there)")


@dataclass
class RobomimicFile:
    path: Path
    task: str
    control_freq: int
    reward_scale: float
    robot: str
    demos: list[str]
    env_args: dict
    #: the RoboSuite release that made the file (``env_args['env_version']``), e.g. (1, 4, 1); None if unrecorded
    env_version: tuple[int, ...] | None = None
    #: ``env_args['env_kwargs']['controller_configs']`` (None if unrecorded)
    controller_config: dict | None = None


#: RoboSuite 1.5 reordered PickPlace's ``object-state``: relative pose first, computed from the cached object pose
OBJECT_LAYOUT_SINCE = (1, 5)


def _version(text) -> tuple[int, ...] | None:
    parts = []
    for token in str(text).split("."):
        digits = "".join(ch for ch in token if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts) or None


def read_robomimic_file(path: str | Path, filter_key: str | None = None) -> RobomimicFile:
    """Open ``path``, read ``env_args`` and the (filtered) demo list; raises :class:`DataError`."""
    path = Path(path)
    with rc.open_hdf5(path) as f:
        data = rc.hdf5_group(f, "data", file=path)
        env_args = rc.read_attr(data, "env_args", file=path, json_value=True)
        if not isinstance(env_args, dict) or "env_name" not in env_args:
            raise DataError("expected a JSON object with 'env_name'", file=path, key="data.attrs['env_args']")
        env_name = env_args["env_name"]
        if env_args.get("type", ROBOSUITE_ENV_TYPE) != ROBOSUITE_ENV_TYPE:
            raise DataError(f"env type {env_args.get('type')} is not RoboSuite ({ROBOSUITE_ENV_TYPE})", file=path,
                            key="data.attrs['env_args']")
        if env_name not in rc.TASKS:
            raise DataError(f"unknown env '{env_name}'; supported: {list(rc.TASKS)}", file=path,
                            key="data.attrs['env_args']")
        kwargs = env_args.get("env_kwargs", {}) or {}
        if env_name == "PickPlaceCan" and _version(env_args.get("env_version", "")) is None:
            raise DataError("no readable 'env_version' in env_args, so the layout of PickPlaceCan's 'object' cannot be "
                            "told: RoboSuite 1.5 puts Can_to_robot0_eef_pos/quat first, earlier releases last "
                            "(robomimic records env_version in every file it writes)", file=path,
                            key="data.attrs['env_args']")
        if filter_key is not None:
            masks = f.get("mask")
            if masks is None or filter_key not in masks:
                available = sorted(masks.keys()) if masks is not None else []
                raise DataError(f"no filter key '{filter_key}' (available: {available})", file=path,
                                key=f"mask/{filter_key}")
            names = rc.read_array(masks, filter_key, file=path, finite=False).tolist()
            demos = rc.demo_names(names, file=path, key=f"mask/{filter_key}")
            missing = [d for d in demos if d not in data]
            if missing:
                raise DataError(f"filter key lists demos that are not in data/: {missing[:5]}", file=path,
                                key=f"mask/{filter_key}")
        else:
            demos = rc.demo_names(list(data.keys()), file=path)
    return RobomimicFile(
        path=path,
        task=env_name,
        control_freq=int(kwargs.get("control_freq", rc.DEFAULT_CONTROL_FREQ)),
        reward_scale=float(kwargs.get("reward_scale", 1.0) or 1.0),
        robot=str(np.atleast_1d(kwargs.get("robots", rc.DEFAULT_ROBOT))[0]),
        demos=demos,
        env_args=env_args,
        env_version=_version(env_args.get("env_version", "")),
        controller_config=kwargs.get("controller_configs"),
    )


def read_demo(f, rf: RobomimicFile, demo: str) -> dict[str, np.ndarray]:
    """The checked arrays of one demo: ``state``, ``environment_state``, ``actions``, ``rewards``, ``dones`` (and the
    gripper pose, ``robot0_eef_pos`` / ``_quat``, and ``object_pose``, the can's pose in a RoboSuite 1.5 PickPlaceCan
    file, else None)."""
    path = rf.path
    grp = rc.hdf5_group(f["data"], demo, file=path, episode=demo)
    obs = rc.hdf5_group(grp, "obs", file=path, episode=demo)
    arrays: dict[str, np.ndarray] = {}
    for key, dim in zip(ROBOSUITE_STATE_KEYS, ROBOSUITE_STATE_DIMS, strict=True):
        arrays[key] = rc.read_array(obs, key, file=path, episode=demo, ndim=2, width=dim)
    object_dim = ROBOSUITE_OBJECT_DIMS[rf.task]
    arrays[ROBOMIMIC_OBJECT_KEY] = rc.read_array(obs, ROBOMIMIC_OBJECT_KEY, file=path, episode=demo, ndim=2,
                                                 width=object_dim)
    actions = rc.read_array(grp, "actions", file=path, episode=demo, ndim=2, width=ROBOSUITE_ACTION_DIM)
    rewards = rc.read_array(grp, "rewards", file=path, episode=demo, ndim=1)
    dones = rc.read_array(grp, "dones", file=path, episode=demo, ndim=1)
    lengths = {f"obs/{k}": len(v) for k, v in arrays.items()}
    lengths.update(actions=len(actions), rewards=len(rewards), dones=len(dones))
    if len(set(lengths.values())) > 1:
        raise DataError(f"ragged demo: per-key lengths {lengths}", file=path, key=f"data/{demo}", episode=demo)
    if len(actions) == 0:
        raise DataError("empty demo (0 frames)", file=path, key=f"data/{demo}/actions", episode=demo)
    # [pos, quat] of the object whose cached relative pose starts a 1.5 object-state (PickPlaceCan), for frame 0;
    # a converted < 1.5 object-state has its frame 0 right already
    object_pose = None
    if rf.task == "PickPlaceCan" and rf.env_version < OBJECT_LAYOUT_SINCE:
        environment_state = can_object_state_as_robosuite15(arrays)
    else:
        environment_state = robosuite_environment_state(arrays)
        if rf.task in ROBOSUITE_CACHED_OBJECT_DIMS:
            object_pose = np.asarray(arrays[ROBOMIMIC_OBJECT_KEY][:, 7:14], dtype=np.float64)
    return {
        "state": robosuite_state(arrays),
        # the gripper's and the object's poses at the file's precision, for frame 0's relative pose
        "robot0_eef_pos": arrays["robot0_eef_pos"],
        "robot0_eef_quat": arrays["robot0_eef_quat"],
        "object_pose": object_pose,
        "environment_state": environment_state,
        "actions": actions.astype(np.float32),
        "rewards": rewards.astype(np.float32),
        "dones": dones,
    }


def can_object_state_as_robosuite15(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """PickPlaceCan's ``object`` of a RoboSuite < 1.5 file, ``[Can_pos, Can_quat, Can_to_robot0_eef_pos, _quat]``
    with the relative pose of the current frame, in the eval env's RoboSuite 1.5 layout and semantics:
    ``[Can_to_robot0_eef_pos, _quat, Can_pos, Can_quat]``, the relative pose being the previous frame's can pose in
    the current gripper frame (1.5 reads the can pose from its observation cache before refreshing it), on frame 0
    the current one (the eval env fills the cache from frame 0 itself). Exact: it recomputes RoboSuite 1.5's
    ``_get_rel_obj_eef_sensor`` from the stored poses."""
    obj = np.asarray(arrays[ROBOMIMIC_OBJECT_KEY], dtype=np.float64)
    can_pos, can_quat = obj[:, 0:3], obj[:, 3:7]
    rel = np.stack([object_in_gripper(can_pos[max(t - 1, 0)], can_quat[max(t - 1, 0)], arrays["robot0_eef_pos"][t],
                                      arrays["robot0_eef_quat"][t]) for t in range(len(obj))])
    return np.concatenate([rel, can_pos, can_quat], axis=1).astype(np.float32)


def object_in_gripper(obj_pos, obj_quat, eef_pos, eef_quat) -> np.ndarray:
    """[pos (3), quat xyzw (4)] of an object's pose in the gripper frame, as RoboSuite's ``_get_rel_obj_eef_sensor``
    computes it (float64)."""
    import robosuite.utils.transform_utils as T

    world_in_gripper = T.pose_inv(T.pose2mat((np.asarray(eef_pos, np.float64), np.asarray(eef_quat, np.float64))))
    pose = T.pose_in_A_to_pose_in_B(T.pose2mat((np.asarray(obj_pos, np.float64), np.asarray(obj_quat, np.float64))),
                                    world_in_gripper)
    return np.concatenate(T.mat2pose(pose))


def first_frame_as_eval_env(environment_state: np.ndarray, object_pose: np.ndarray | None, eef_pos: np.ndarray,
                            eef_quat: np.ndarray, task: str) -> tuple[np.ndarray, bool]:
    """``environment_state`` (RoboSuite 1.5 layout) with frame 0's cache-computed dims
    (``ROBOSUITE_CACHED_OBJECT_DIMS``) set to what the eval env emits after reset, the object's frame-0 pose
    (``object_pose``, (T, 7) [pos, quat]) in the frame-0 gripper frame, and whether anything changed. robomimic's
    ``dataset_states_to_obs`` fills them from the observation cache of the random state it reset to before the
    demo's first state."""
    dims = ROBOSUITE_CACHED_OBJECT_DIMS.get(task)
    if dims is None or object_pose is None or not len(environment_state):
        return environment_state, False
    first = object_in_gripper(object_pose[0, :3], object_pose[0, 3:], eef_pos[0], eef_quat[0])
    first = first.astype(environment_state.dtype)
    if np.allclose(environment_state[0, dims], first, atol=1e-6):
        return environment_state, False
    out = environment_state.copy()
    out[0, dims] = first
    return out, True


def episode_from_demo(arrays: dict[str, np.ndarray], *, reward_scale: float, keep_after_success: bool,
                      task_text: str, demo: str) -> Episode:
    success = arrays["rewards"] >= reward_scale - 1e-6
    end = len(success)
    first = rc.first_success(success)
    if first is not None and not keep_after_success:
        end = first + 1
    frames = {
        OBS_STATE: arrays["state"][:end],
        OBS_ENV_STATE: arrays["environment_state"][:end],
        ACTION: arrays["actions"][:end],
    }
    frames.update(reward_done_success(arrays["rewards"][:end], terminal_at_end=bool(success[end - 1]),
                                      success=success[:end]))
    return Episode(frames=frames, task=task_text, source_id=demo)


def convert(path: str | Path, *, repo_id: str, root: str | Path, filter_key: str | None = None,
            task_text: str | None = None, keep_after_success: bool = False, overwrite: bool = False) -> DatasetSummary:
    """Convert a robomimic low-dim hdf5 (see the module docstring); returns the writer's summary."""
    check_target(root, overwrite)
    rf = read_robomimic_file(path, filter_key)
    text = task_text or rc.task_text(rf.task)
    # validate every demo before anything is written (cheap: low-dim arrays)
    with rc.open_hdf5(rf.path) as f:
        for demo in rf.demos:
            read_demo(f, rf, demo)

    first_frames_fixed: list[str] = []

    def episodes() -> Iterator[Episode]:
        with rc.open_hdf5(rf.path) as f:
            for demo in rf.demos:
                arrays = read_demo(f, rf, demo)
                arrays["environment_state"], fixed = first_frame_as_eval_env(
                    arrays["environment_state"], arrays["object_pose"], arrays["robot0_eef_pos"],
                    arrays["robot0_eef_quat"], rf.task)
                if fixed:
                    first_frames_fixed.append(demo)
                yield episode_from_demo(arrays, reward_scale=rf.reward_scale,
                                        keep_after_success=keep_after_success, task_text=text, demo=demo)
        meta["first_frame_cached_dims_recomputed"] = first_frames_fixed

    meta = {
        "source": "gralp-convert robomimic",
        "file": str(rf.path.resolve()),
        "task": rf.task,
        "filter_key": filter_key,
        "demos": rf.demos,
        "env_args": rf.env_args,
        "robot": rf.robot,
        "control_freq": rf.control_freq,
        "arm_controller": rc.arm_settings(rf.controller_config),
        "ends_at_first_success": not keep_after_success,
        "object_layout": ("as stored" if rf.task != "PickPlaceCan" or rf.env_version >= OBJECT_LAYOUT_SINCE
                          else f"converted to RoboSuite 1.5's from {'.'.join(map(str, rf.env_version))}'s"),
        "eval_env_mismatch": rc.eval_env_mismatch(rf.controller_config, rf.control_freq, file=rf.path),
    }
    return write_lerobot_dataset(
        episodes(), repo_id=repo_id, root=root, fps=rf.control_freq, layout=robosuite_layout(rf.task),
        overwrite=overwrite, robot_type=rf.robot.lower(), gralp_meta=meta, source=rf.path, total=len(rf.demos),
        desc=f"robomimic {rf.task}",
    )


def run(args: argparse.Namespace) -> DatasetSummary:
    return convert(args.path, repo_id=args.repo_id, root=args.root, filter_key=args.filter_key,
                   task_text=args.task, keep_after_success=args.keep_after_success, overwrite=args.overwrite)
