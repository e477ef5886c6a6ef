"""``gralp-collect robosuite``: scripted RoboSuite demonstrations straight into a LeRobotDataset.

    gralp-collect robosuite --task Lift --episodes 50 --repo-id local/lift-scripted --root OUT \\
        [--seed 0] [--noise STD] [--keep-failures] [--varied [--pause-prob P]] [--early-close N] [--images]
        [--raw-hdf5 DEMO.hdf5] [--horizon H] [--dense-reward]

The experts (:mod:`lerobot_gralp.data.scripted`) act through the same gym env that ``lerobot-eval`` uses
(:class:`lerobot_gralp.envs.robosuite_env.RobosuiteGymEnv`), so observation layout, action scaling, reward and
success detection are shared with evaluation. ``--varied`` draws a style per episode (two strategies, speed, hover
height, pauses: :mod:`lerobot_gralp.data.scripted`), recorded per episode in ``meta/gralp.json``
(``stats.styles``); ``--pause-prob`` sets the pauses' chance per step (below 1; 0 for none: the same attempt seed
then draws the same strategy, speed and height). ``--early-close N`` makes the first N grasp attempts of every
episode flawed (the gripper closes 5 cm short of the object; the expert retries). Attempt ``i`` is seeded with
``seed + i``. ``--episodes N`` is the number of episodes written: failed attempts are dropped and retried with the
next seed (at most ``--max-attempts`` attempts, default 10 N), unless ``--keep-failures`` keeps every attempt (then
exactly N attempts are made); when fewer than N succeed within the attempts, the command fails (exit status 2,
nothing written) unless ``--allow-fewer`` writes the ones it has. Episodes end at success (``next.done`` True) or
at the horizon (``next.done`` False); ``next.success`` is set per frame; fps is the control frequency (20).

``--raw-hdf5 DEMO.hdf5`` also records the rollouts with RoboSuite's own ``DataCollectionWrapper`` (flattened
simulator states, actions and the model xml of every episode, in its ``state_*.npz`` / ``model.xml``
files) and gathers them into a RoboSuite ``demo.hdf5`` with exactly the layout of RoboSuite's
``scripts/collect_human_demonstrations.py::gather_demonstrations_as_hdf5`` (see :func:`gather_demo_hdf5`):
successful episodes only, as RoboSuite keeps them, in collection order. It is the input of
``gralp-convert robosuite``, which regenerates exactly the frames written here. The wrapper starts every
episode by reloading the model from its xml (its trick for deterministic playback); that re-seats the
controller's nullspace target at the noiseless initial joint positions, so rollouts with ``--raw-hdf5``
start from the same states as without it but drift apart by millimetres after a few steps.

The per-episode seeds, success flags and the attempt success rate go to ``meta/gralp.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from glob import glob
from pathlib import Path

import numpy as np

from . import robosuite_common as rc
from .layout import robosuite_layout
from .scripted import PAUSE_PROB
from .writer import (
    DataError,
    DatasetSummary,
    Episode,
    TargetExistsError,
    check_target,
    target_lock,
    write_lerobot_dataset,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, choices=rc.TASKS, help="RoboSuite task")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes to write")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first attempt (attempt i: seed + i)")
    parser.add_argument("--noise", type=float, default=0.0, metavar="STD",
                        help="std of Gaussian noise on the 6 arm action dims (default 0: clean expert)")
    parser.add_argument("--varied", action="store_true",
                        help="demos that look like several operators: per episode one of two strategies (from above, "
                             "or via a waypoint beside the object with the gripper turned), a random speed and hover "
                             "height, and short pauses")
    parser.add_argument("--pause-prob", type=float, default=None, metavar="P",
                        help="with --varied: chance per step of starting a 3-8 step pause "
                             f"(default {PAUSE_PROB}; 0: no pauses)")
    parser.add_argument("--early-close", type=int, default=0, metavar="N",
                        help="flawed demos: the first N grasp attempts of each episode close the gripper 5 cm above "
                             "the object, on nothing, before the expert retries and grasps (default 0)")
    add_attempt_arguments(parser)
    parser.add_argument("--images", action="store_true",
                        help="also record 84x84 agentview frames (stored as video; ~10x slower)")
    parser.add_argument("--camera", default=rc.DEFAULT_CAMERA, help="camera for --images (default agentview)")
    parser.add_argument("--raw-hdf5", default=None, metavar="DEMO.hdf5",
                        help="also write a RoboSuite demo.hdf5 (states + actions) of the successful episodes")
    parser.add_argument("--raw-dir", default=None,
                        help="with --raw-hdf5: keep DataCollectionWrapper's episode folders "
                             "(model.xml, state_*.npz) in this folder")
    parser.add_argument("--horizon", type=int, default=None,
                        help=f"episode step limit (default {rc.DEFAULT_HORIZON})")
    parser.add_argument("--dense-reward", action="store_true",
                        help="RoboSuite's staged reward shaping instead of the sparse 1-on-success reward")
    parser.add_argument("--task-text", default=None, help="task string stored with every frame")


def add_attempt_arguments(parser: argparse.ArgumentParser) -> None:
    """``--keep-failures``, ``--max-attempts``, ``--allow-fewer``: what a collector does with failed attempts."""
    parser.add_argument("--keep-failures", action="store_true",
                        help="keep unsuccessful episodes (default: only successes are written)")
    parser.add_argument("--max-attempts", type=int, default=None,
                        help="give up after this many attempts without --keep-failures (default 10 x episodes)")
    parser.add_argument("--allow-fewer", action="store_true",
                        help="write the successful episodes found within --max-attempts even when they are fewer "
                             "than --episodes (default: fail with exit status 2 and write nothing)")


@dataclass
class CollectionStats:
    """What a collection run did (printed and stored in ``meta/gralp.json``)."""

    task: str
    attempts: int = 0
    successes: int = 0
    steps: int = 0
    seconds: float = 0.0
    seeds: list[int] = field(default_factory=list)  # of the written episodes
    success: list[bool] = field(default_factory=list)  # of the written episodes
    styles: list[dict] = field(default_factory=list)  # of the written episodes, with --varied

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0

    def line(self) -> str:
        speed = self.steps / self.seconds if self.seconds > 0 else 0.0
        return (
            f"scripted {self.task}: {self.successes}/{self.attempts} attempts successful "
            f"({100 * self.success_rate:.1f}%), {len(self.seeds)} episodes kept, "
            f"{self.steps} env steps at {speed:.0f} steps/s"
        )


def attempt_budget(args: argparse.Namespace) -> int:
    """How many attempts a collector makes: exactly ``--episodes`` with ``--keep-failures``, else
    ``--max-attempts`` (default 10 x ``--episodes``). The two flags together are refused rather than one
    silently ignored."""
    if args.max_attempts is not None and args.keep_failures:
        raise DataError(f"--max-attempts {args.max_attempts} has no effect with --keep-failures (every attempt "
                        f"is kept, so exactly --episodes {args.episodes} are made): drop one of the two")
    if args.max_attempts is not None and args.max_attempts < 1:
        raise DataError(f"--max-attempts must be >= 1, got {args.max_attempts}")
    return args.episodes if args.keep_failures else (args.max_attempts or 10 * args.episodes)


def check_shortfall(stats: CollectionStats, args: argparse.Namespace) -> None:
    """After the last attempt: fail (:class:`DataError`, nothing written) when fewer than ``--episodes``
    episodes were kept, unless ``--allow-fewer`` (then warn)."""
    if len(stats.seeds) >= args.episodes:
        return
    shortfall = (f"only {len(stats.seeds)} of the {args.episodes} episodes asked for succeeded in "
                 f"{stats.attempts} attempts")
    if not getattr(args, "allow_fewer", False):
        raise DataError(f"{shortfall}; nothing written: raise --max-attempts, pass --keep-failures, or pass "
                        f"--allow-fewer to write the {len(stats.seeds)}")
    print(f"gralp-collect: warning: {shortfall}; writing those {len(stats.seeds)} (--allow-fewer)", file=sys.stderr)


class RawDemoRecorder:
    """Records rollouts with RoboSuite's ``DataCollectionWrapper`` into a folder.

    The folder is temporary (``.<name>.raw-*`` beside the hdf5; a killed run's is removed by the next) unless
    ``keep_dir`` is given: then the wrapper's episode folders stay there, with ``demos.json`` mapping
    ``demo_<n>`` to its folder.
    """

    def __init__(self, parent: Path, keep_dir: Path | None = None, name: str = "demo.hdf5"):
        self.keep = keep_dir is not None
        if keep_dir is not None:
            if keep_dir.exists() and any(keep_dir.iterdir()):
                raise TargetExistsError(f"raw episode folder '{keep_dir}' exists and is not empty")
            keep_dir.mkdir(parents=True, exist_ok=True)
            self.directory = keep_dir
        else:
            parent.mkdir(parents=True, exist_ok=True)
            self.directory = Path(tempfile.mkdtemp(prefix=f".{name}.raw-", dir=parent))
        self.wrapper = None
        self.kept: list[str] = []  # episode folders of successful episodes, in order

    def wrap(self, env):
        """``raw_env_wrapper`` for :class:`RobosuiteGymEnv`."""
        from robosuite.wrappers import DataCollectionWrapper

        self.wrapper = DataCollectionWrapper(env, str(self.directory))
        return self.wrapper

    def mark(self, success: bool) -> None:
        """Align the wrapper's success flag with the env's (it checks before the final kinematics update)."""
        self.wrapper.successful = bool(success)

    def episode_done(self, success: bool) -> None:
        if success:
            self.kept.append(self.wrapper.ep_directory)

    def cleanup(self) -> None:
        if self.keep:
            mapping = {f"demo_{n}": Path(d).name for n, d in enumerate(self.kept, start=1)}
            (self.directory / "demos.json").write_text(json.dumps(mapping, indent=2))
        else:
            shutil.rmtree(self.directory, ignore_errors=True)


def gather_demo_hdf5(episode_dirs: Sequence[str], out_path: str | os.PathLike, env_name: str, env_info: str) -> int:
    """Write a RoboSuite ``demo.hdf5`` from ``DataCollectionWrapper`` episode folders.

    Line for line the layout of RoboSuite's ``gather_demonstrations_as_hdf5`` (``data`` attrs ``date``,
    ``time``, ``repository_version``, ``env``, ``env_info``; ``data/demo_<n>`` from 1 with attr
    ``model_file`` and datasets ``states`` (T x state_dim) and ``actions`` (T x 7), the state recorded after
    the last action dropped), except that the episodes are the given folders in the given order
    (RoboSuite's walks ``os.listdir`` order and re-reads success flags). Returns the number of demos.
    """
    import h5py
    import robosuite

    with h5py.File(out_path, "w") as f:
        grp = f.create_group("data")
        for n, ep_dir in enumerate(episode_dirs, start=1):
            states, actions = [], []
            for state_file in sorted(glob(os.path.join(ep_dir, "state_*.npz"))):
                dic = np.load(state_file, allow_pickle=True)
                states.extend(dic["states"])
                actions.extend(ai["actions"] for ai in dic["action_infos"])
            # states were recorded AFTER each action, so there is one more state than actions
            del states[-1]
            if len(states) != len(actions) or not states:
                raise RuntimeError(f"episode folder {ep_dir}: {len(states)} states for {len(actions)} actions")
            ep_grp = grp.create_group(f"demo_{n}")
            ep_grp.attrs["model_file"] = Path(ep_dir, "model.xml").read_text()
            ep_grp.create_dataset("states", data=np.array(states))
            ep_grp.create_dataset("actions", data=np.array(actions))
        now = datetime.datetime.now()
        grp.attrs["date"] = f"{now.month}-{now.day}-{now.year}"
        grp.attrs["time"] = f"{now.hour}:{now.minute}:{now.second}"
        grp.attrs["repository_version"] = robosuite.__version__
        grp.attrs["env"] = env_name
        grp.attrs["env_info"] = env_info
    return len(episode_dirs)


def collect_episodes(
    env,
    expert,
    *,
    episodes: int,
    seed: int,
    keep_failures: bool,
    max_attempts: int,
    task_text: str,
    stats: CollectionStats,
    recorder: RawDemoRecorder | None = None,
) -> Iterator[Episode]:
    """Yield ``episodes`` scripted episodes (see the module docstring), updating ``stats`` as it goes."""
    from .scripted import run_episode

    quiet = contextlib.redirect_stdout(io.StringIO()) if recorder is not None else contextlib.nullcontext()
    kept = 0
    while kept < episodes and stats.attempts < max_attempts:
        attempt_seed = seed + stats.attempts
        expert.reset(rng=np.random.default_rng(attempt_seed))
        start = time.perf_counter()
        with quiet:  # DataCollectionWrapper prints a line per episode folder
            rollout = run_episode(env, expert, seed=attempt_seed, on_step=recorder.mark if recorder else None)
        stats.seconds += time.perf_counter() - start
        stats.attempts += 1
        stats.steps += len(rollout["actions"])
        success = rollout["terminated"]
        stats.successes += int(success)
        if recorder is not None:
            recorder.episode_done(success)
        if not (success or keep_failures):
            continue
        kept += 1
        stats.seeds.append(attempt_seed)
        stats.success.append(bool(success))
        if expert.varied:
            stats.styles.append(expert.style.to_dict())
        yield rc.build_episode(
            rollout["observations"], rollout["actions"], rollout["rewards"], rollout["successes"],
            terminal=success, task=task_text, source_id=f"seed {attempt_seed}",
        )


def run(args: argparse.Namespace) -> DatasetSummary:
    if not args.raw_hdf5:
        return _run(args)
    raw_path = Path(args.raw_hdf5).resolve()
    with target_lock(raw_path):  # held while the raw file is made: what a killed run left can be removed
        for leftover in [*raw_path.parent.glob(f".{raw_path.name}.partial-*"),
                         *raw_path.parent.glob(f".{raw_path.name}.raw-*")]:
            if leftover.is_dir():
                shutil.rmtree(leftover)
            else:
                leftover.unlink()
        return _run(args)


def _run(args: argparse.Namespace) -> DatasetSummary:
    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

    from .scripted import make_expert

    task = rc.check_task(args.task)
    if args.episodes < 1:
        raise DataError(f"--episodes must be >= 1, got {args.episodes}")
    if args.noise < 0:
        raise DataError(f"--noise must be >= 0, got {args.noise}")
    varied = bool(getattr(args, "varied", False))
    pause_prob = getattr(args, "pause_prob", None)
    if pause_prob is not None and not varied:
        raise DataError("--pause-prob needs --varied (the clean script never pauses)")
    if pause_prob is not None and not 0.0 <= pause_prob < 1.0:  # at 1 the arm would never move
        raise DataError(f"--pause-prob must be in [0, 1), got {pause_prob}")
    pause_prob = PAUSE_PROB if pause_prob is None else pause_prob
    early_close = int(getattr(args, "early_close", 0) or 0)
    if early_close < 0:
        raise DataError(f"--early-close must be >= 0, got {early_close}")
    horizon = args.horizon if args.horizon is not None else rc.default_horizon(task)
    max_attempts = attempt_budget(args)
    text = args.task_text or rc.task_text(task)
    cameras = (args.camera,) if args.images else ()
    raw_path = Path(args.raw_hdf5).resolve() if args.raw_hdf5 else None
    if raw_path is not None and raw_path.exists() and not args.overwrite:
        raise TargetExistsError(f"raw demo file '{raw_path}' already exists; pass --overwrite to replace it")
    check_target(args.root, args.overwrite)

    raw_dir = getattr(args, "raw_dir", None)
    if raw_dir and raw_path is None:
        raise DataError("--raw-dir needs --raw-hdf5")
    recorder = RawDemoRecorder(raw_path.parent, Path(raw_dir) if raw_dir else None, raw_path.name) if raw_path else None
    env = RobosuiteGymEnv(
        task=task,
        episode_length=horizon,
        obs_type="state+pixels" if cameras else "state",
        camera_name=args.camera,
        render_mode=None,
        dense_reward=args.dense_reward,
        raw_env_wrapper=recorder.wrap if recorder else None,
    )
    _ = env.robosuite_env  # build the simulator now, so the speed reported is the collection speed
    expert = make_expert(task, noise=args.noise, varied=varied, pause_prob=pause_prob, early_close=early_close)
    stats = CollectionStats(task=task)
    raw_tmp = raw_path.parent / f".{raw_path.name}.partial-{os.getpid()}" if raw_path else None

    def episodes() -> Iterator[Episode]:
        yield from collect_episodes(
            env, expert, episodes=args.episodes, seed=args.seed, keep_failures=args.keep_failures,
            max_attempts=max_attempts, task_text=text, stats=stats, recorder=recorder,
        )
        check_shortfall(stats, args)
        gralp_meta["stats"] = {**stats.__dict__, "success_rate": stats.success_rate}
        if recorder is not None:  # the last episode is flushed on close
            with contextlib.redirect_stdout(io.StringIO()):
                env.close()
            config = rc.controller_configs(env.controller, env.robot)
            gather_demo_hdf5(recorder.kept, raw_tmp, task, rc.env_info_json(task, env.robot, config, env.control_freq))

    gralp_meta = {
        "source": "gralp-collect robosuite",
        "task": task,
        "robot": env.robot,
        "controller": env.controller,
        "arm_controller": rc.arm_settings(rc.controller_configs(env.controller, env.robot)),
        "control_freq": env.control_freq,
        "horizon": horizon,
        "noise": args.noise,
        "varied": varied,
        "pause_prob": pause_prob if varied else None,
        "early_close": early_close,
        "dense_reward": bool(args.dense_reward),
        "keep_failures": bool(args.keep_failures),
        "raw_hdf5": str(raw_path) if raw_path else None,
        "stats": {},  # filled in once the last episode has been collected (before the writer saves it)
    }
    try:
        summary = write_lerobot_dataset(
            episodes(),
            repo_id=args.repo_id,
            root=args.root,
            fps=env.control_freq,
            layout=robosuite_layout(task, cameras),
            overwrite=args.overwrite,
            robot_type=env.robot.lower(),
            gralp_meta=gralp_meta,
            total=args.episodes,
            desc=f"collect {task}",
        )
        if raw_tmp is not None:
            os.replace(raw_tmp, raw_path)
    finally:
        env.close()
        if recorder is not None:
            recorder.cleanup()
        if raw_tmp is not None and raw_tmp.exists():
            raw_tmp.unlink()
    summary.extra.update(stats=stats, raw_hdf5=raw_path)
    print(stats.line() + (f"; raw demo.hdf5 with {len(recorder.kept)} demos at {raw_path}" if recorder else ""))
    return summary
