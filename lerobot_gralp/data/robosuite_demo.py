"""``gralp-convert robosuite DEMO.hdf5``: RoboSuite demonstrations (simulator states + actions) -> LeRobotDataset.

    gralp-convert robosuite demo.hdf5 --repo-id local/lift --root OUT [--task "lift the cube"]
        [--images agentview] [--dense-reward] [--keep-after-success] [--replay-tol 1e-6] [--on-replay-mismatch warn]

Input: the ``demo.hdf5`` of RoboSuite's ``DataCollectionWrapper`` + ``gather_demonstrations_as_hdf5`` (or of
``gralp-collect robosuite --raw-hdf5``): ``data`` attrs ``env`` and ``env_info`` (JSON: ``env_name``,
``robots``, ``controller_configs``, optional ``control_freq``, default 20), groups ``data/demo_<n>`` with attr
``model_file`` and datasets ``states`` (T x (1 + nq + nv)) and ``actions`` (T x 7). Demos are converted in
``int(n)`` order.

The file stores no observations or rewards: they are regenerated in the real RoboSuite env the way
robomimic's ``dataset_states_to_obs.py`` does it, per demo:

1. ``reset_from_xml_string(model_file)`` (RoboSuite rewrites the asset paths to this installation);
2. observations: for each t, ``sim.set_state_from_flattened(states[t])``, ``forward``, read through
   :class:`~lerobot_gralp.data.robosuite_common.ObservationReader` (the code the eval env uses);
3. replay check, reward and success: from ``states[t]`` step ``actions[t]`` and compare the simulator state
   with ``states[t + 1]`` (max absolute deviation over time, qpos and qvel; above ``--replay-tol`` it is an
   error naming the demo and step, or a warning with ``--on-replay-mismatch warn``); ``next.reward`` /
   ``next.success`` come from the env on ``states[t + 1]`` (on the stepped state for the last action).

Episodes end at the first success (``next.done`` True), as the eval env terminates there: human
RoboSuite demos keep going for a few steps after success. ``--keep-after-success`` keeps every frame.
All input checks (missing keys, ragged lengths, NaN/inf, empty demos, wrong action dimension, unknown
env, unreadable file) run before the first replay; each is a :class:`~lerobot_gralp.data.writer.DataError`
naming file, key and demo.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import robosuite_common as rc
from .layout import ROBOSUITE_ACTION_DIM, robosuite_layout
from .writer import DataError, DatasetSummary, Episode, check_target, write_lerobot_dataset

logger = logging.getLogger(__name__)

#: default bound on |replayed state - stored state|; the same installation reproduces states exactly
DEFAULT_REPLAY_TOL = 1e-6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="DEMO.hdf5", help="RoboSuite demo.hdf5 (states + actions)")
    parser.add_argument("--task", default=None, help="task string stored with every frame (default per env)")
    parser.add_argument("--images", nargs="+", default=[], metavar="CAMERA",
                        help="render these cameras (e.g. agentview) as 84x84 video features")
    parser.add_argument("--image-size", type=int, default=rc.DEFAULT_IMAGE_SIZE[0], help="image height = width")
    parser.add_argument("--dense-reward", action="store_true",
                        help="RoboSuite's staged reward shaping instead of the sparse 1-on-success reward")
    parser.add_argument("--keep-after-success", action="store_true",
                        help="keep the frames after the first success (default: the episode ends there)")
    parser.add_argument("--replay-tol", type=float, default=DEFAULT_REPLAY_TOL,
                        help=f"max |replayed - stored state| (default {DEFAULT_REPLAY_TOL:g})")
    parser.add_argument("--on-replay-mismatch", choices=("error", "warn"), default="error",
                        help="what a replay deviation above --replay-tol does (default error)")


@dataclass
class DemoFile:
    """A validated demo.hdf5: env settings and the demos in order (arrays are re-read when replayed)."""

    path: Path
    task: str
    robot: str
    controller_config: dict
    control_freq: int
    demos: list[str]
    lengths: dict[str, int]
    state_dims: dict[str, int]


def read_demo_file(path: str | Path) -> DemoFile:
    """Open and fully validate ``path``; raises :class:`DataError` on the first problem."""
    path = Path(path)
    with rc.open_hdf5(path) as f:
        data = rc.hdf5_group(f, "data", file=path)
        env_name = str(rc.read_attr(data, "env", file=path))
        if env_name not in rc.TASKS:
            raise DataError(f"unknown env '{env_name}'; supported: {list(rc.TASKS)}", file=path,
                            key="data.attrs['env']")
        env_info = rc.read_attr(data, "env_info", file=path, json_value=True)
        if not isinstance(env_info, dict):
            raise DataError("expected a JSON object", file=path, key="data.attrs['env_info']")
        if env_info.get("env_name", env_name) != env_name:
            raise DataError(f"env_name '{env_info['env_name']}' disagrees with data.attrs['env'] '{env_name}'",
                            file=path, key="data.attrs['env_info']")
        robots = env_info.get("robots", rc.DEFAULT_ROBOT)
        robots = [robots] if isinstance(robots, str) else list(robots)
        if len(robots) != 1:
            raise DataError(f"expected one robot, got {robots}", file=path, key="data.attrs['env_info']")
        if "controller_configs" not in env_info:
            raise DataError("env_info has no 'controller_configs'", file=path, key="data.attrs['env_info']")
        demos = rc.demo_names([k for k in data.keys()], file=path)
        lengths, state_dims = {}, {}
        for demo in demos:
            grp = rc.hdf5_group(data, demo, file=path, episode=demo)
            rc.read_attr(grp, "model_file", file=path, episode=demo)
            states = rc.read_array(grp, "states", file=path, episode=demo, ndim=2)
            actions = rc.read_array(grp, "actions", file=path, episode=demo, ndim=2, width=ROBOSUITE_ACTION_DIM)
            if len(states) == 0:
                raise DataError("empty demo (0 frames)", file=path, key=f"data/{demo}/states", episode=demo)
            if len(states) != len(actions):
                raise DataError(f"ragged demo: {len(states)} states but {len(actions)} actions", file=path,
                                key=f"data/{demo}/actions", episode=demo)
            lengths[demo] = len(actions)
            state_dims[demo] = states.shape[1]
    return DemoFile(
        path=path,
        task=env_name,
        robot=robots[0],
        controller_config=env_info["controller_configs"],
        control_freq=int(env_info.get("control_freq", rc.DEFAULT_CONTROL_FREQ)),
        demos=demos,
        lengths=lengths,
        state_dims=state_dims,
    )


@dataclass
class ReplayReport:
    demo: str
    frames: int
    max_deviation: float
    worst_step: int  # action index whose result deviated most (-1 when the demo has one action)


class DemoReplayer:
    """Regenerates layout frames of the demos of one :class:`DemoFile` in the real RoboSuite env."""

    def __init__(self, demo_file: DemoFile, *, cameras: tuple[str, ...] = (), image_size=rc.DEFAULT_IMAGE_SIZE,
                 dense_reward: bool = False):
        self.file = demo_file
        self.env = rc.make_env(
            demo_file.task,
            robot=demo_file.robot,
            controller_config=demo_file.controller_config,
            control_freq=demo_file.control_freq,
            dense_reward=dense_reward,
            offscreen=bool(cameras),
        )
        self.reader = rc.ObservationReader(cameras, image_size)

    def close(self) -> None:
        self.env.close()

    def check_state_dims(self) -> None:
        """Every demo's states must have 1 + nq + nv values (time, qpos, qvel) for this task's model."""
        for demo, dim in self.file.state_dims.items():
            self._check_state_dim(demo, dim)

    def _check_state_dim(self, demo: str, dim: int) -> None:
        expected = 1 + self.env.sim.model.nq + self.env.sim.model.nv
        if dim != expected:
            raise DataError(f"states have {dim} values per frame but the '{self.file.task}' model needs "
                            f"{expected} (time + nq + nv)", file=self.file.path, key=f"data/{demo}/states",
                            episode=demo)

    def _set(self, state: np.ndarray) -> None:
        self.env.sim.set_state_from_flattened(state)
        self.env.sim.forward()

    def replay(self, demo: str, states: np.ndarray, actions: np.ndarray, model_file: str, *,
               stop_at_success: bool) -> tuple[dict, ReplayReport]:
        """(rollout dict for :func:`robosuite_common.build_episode`, replay report) of one demo."""
        env = self.env
        env.reset_from_xml_string(model_file)
        env.sim.reset()
        self._check_state_dim(demo, states.shape[1])  # against the demo's own model
        # pass 1: step every action from its stored state -> deviation, reward and success of the next state
        T = len(actions)
        rewards, successes, deviations = [], [], []
        for t in range(T):
            self._set(states[t])
            env.step(actions[t])
            env.sim.forward()
            if t + 1 < T:
                deviations.append(float(np.max(np.abs(env.sim.get_state().flatten() - states[t + 1]))))
                self._set(states[t + 1])
            rewards.append(float(env.reward(actions[t])))
            successes.append(bool(env._check_success()))
            if stop_at_success and successes[-1]:
                break
        n = len(rewards)
        # pass 2: observations of the kept frames, read from the stored states in order
        self.reader.reset()
        observations = []
        for t in range(n):
            self._set(states[t])
            observations.append(self.reader.read(env)[1])
        worst = int(np.argmax(deviations)) if deviations else -1
        report = ReplayReport(demo, n, max(deviations) if deviations else 0.0, worst)
        rollout = {
            "observations": observations,
            "actions": np.asarray(actions[:n], dtype=np.float32),
            "rewards": np.asarray(rewards, dtype=np.float32),
            "successes": np.asarray(successes, dtype=bool),
            "terminated": bool(successes[-1]),
        }
        return rollout, report


def iter_episodes(demo_file: DemoFile, replayer: DemoReplayer, *, task_text: str, stop_at_success: bool,
                  replay_tol: float, on_mismatch: str, reports: list[ReplayReport]) -> Iterator[Episode]:
    path = demo_file.path
    with rc.open_hdf5(path) as f:
        for demo in demo_file.demos:
            grp = f["data"][demo]
            states = rc.read_array(grp, "states", file=path, episode=demo, ndim=2)
            actions = rc.read_array(grp, "actions", file=path, episode=demo, ndim=2, width=ROBOSUITE_ACTION_DIM)
            model_file = rc.read_attr(grp, "model_file", file=path, episode=demo)
            rollout, report = replayer.replay(demo, states, actions, model_file, stop_at_success=stop_at_success)
            reports.append(report)
            if report.max_deviation > replay_tol:
                msg = (f"replaying action {report.worst_step} from states[{report.worst_step}] deviates from "
                       f"states[{report.worst_step + 1}] by {report.max_deviation:.3g} (> --replay-tol {replay_tol:g})")
                if on_mismatch == "error":
                    raise DataError(msg + "; the demo does not replay in this RoboSuite/MuJoCo installation "
                                    "(pass --on-replay-mismatch warn to convert anyway)",
                                    file=path, key=f"data/{demo}/states", episode=demo)
                logger.warning("file '%s', demo %s: %s", path, demo, msg)
            yield rc.build_episode(
                rollout["observations"], rollout["actions"], rollout["rewards"], rollout["successes"],
                terminal=rollout["terminated"], task=task_text, source_id=demo,
            )


def convert(
    path: str | Path,
    *,
    repo_id: str,
    root: str | Path,
    task_text: str | None = None,
    cameras: tuple[str, ...] = (),
    image_size: int = rc.DEFAULT_IMAGE_SIZE[0],
    dense_reward: bool = False,
    keep_after_success: bool = False,
    replay_tol: float = DEFAULT_REPLAY_TOL,
    on_mismatch: str = "error",
    overwrite: bool = False,
) -> DatasetSummary:
    """Convert a RoboSuite demo.hdf5 (see the module docstring); returns the writer's summary."""
    check_target(root, overwrite)
    demo_file = read_demo_file(path)
    size = (image_size, image_size)
    replayer = DemoReplayer(demo_file, cameras=tuple(cameras), image_size=size, dense_reward=dense_reward)
    try:
        replayer.check_state_dims()
    except DataError:
        replayer.close()
        raise
    reports: list[ReplayReport] = []
    meta = {
        "source": "gralp-convert robosuite",
        "file": str(Path(path).resolve()),
        "task": demo_file.task,
        "robot": demo_file.robot,
        "control_freq": demo_file.control_freq,
        "arm_controller": rc.arm_settings(demo_file.controller_config),
        "dense_reward": dense_reward,
        "ends_at_first_success": not keep_after_success,
        "replay": {},  # filled once every demo has been replayed
        "eval_env_mismatch": rc.eval_env_mismatch(demo_file.controller_config, demo_file.control_freq,
                                                  file=demo_file.path),
    }

    def episodes() -> Iterator[Episode]:
        yield from iter_episodes(demo_file, replayer, task_text=task_text or rc.task_text(demo_file.task),
                                 stop_at_success=not keep_after_success, replay_tol=replay_tol,
                                 on_mismatch=on_mismatch, reports=reports)
        meta["replay"] = {
            "tolerance": replay_tol,
            "max_deviation": max(r.max_deviation for r in reports),
            "per_demo": {r.demo: r.max_deviation for r in reports},
        }

    try:
        summary = write_lerobot_dataset(
            episodes(), repo_id=repo_id, root=root, fps=demo_file.control_freq,
            layout=robosuite_layout(demo_file.task, tuple(cameras), size), overwrite=overwrite,
            robot_type=demo_file.robot.lower(), gralp_meta=meta, source=demo_file.path,
            total=len(demo_file.demos), desc=f"replay {demo_file.task}",
        )
    finally:
        replayer.close()
    summary.extra["replay"] = reports
    return summary


def run(args: argparse.Namespace) -> DatasetSummary:
    summary = convert(
        args.path, repo_id=args.repo_id, root=args.root, task_text=args.task, cameras=tuple(args.images),
        image_size=args.image_size, dense_reward=args.dense_reward, keep_after_success=args.keep_after_success,
        replay_tol=args.replay_tol, on_mismatch=args.on_replay_mismatch, overwrite=args.overwrite,
    )
    reports = summary.extra["replay"]
    worst = max(reports, key=lambda r: r.max_deviation)
    print(f"replay check: {len(reports)} demos, max |replayed - stored state| = {worst.max_deviation:.3g} "
          f"(demo {worst.demo}, tolerance {args.replay_tol:g})", file=sys.stdout)
    return summary
