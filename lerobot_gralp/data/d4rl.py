"""``gralp-convert d4rl FILE.hdf5 --env pen|door|hammer|relocate|kitchen``: D4RL hdf5 -> LeRobotDataset v3.

Input: one D4RL dataset file (``OfflineEnv.get_dataset`` in D4RL ``d4rl/offline_env.py``): top-level
``observations`` (N, obs_dim), ``actions`` (N, act_dim), ``rewards`` (N,), ``terminals`` (N,) (bool, or
float 0/1 as D4RL's kitchen generator writes them), optional ``timeouts`` (N,), optional ``infos/*`` and
``metadata/*``. Those four required keys are the ones D4RL's own loader requires.

Episodes: an episode ends on the first frame where ``terminals`` or ``timeouts`` is set (D4RL
``sequence_dataset`` / ``qlearning_dataset`` semantics). ``next.done`` is True only on the last frame of
an episode that ended on a *terminal* (D4RL pen: the pen fell; Kitchen: the rule under "Mapping"); a
time-out is not a terminal. Frames after the last end flag (D4RL's ``*-cloned`` files end mid-demo, where the tiled
human demos were cut) are **kept as one more episode ending in a time-out** (``next.done`` False, a
warning says how many frames), not dropped: they are valid transitions.

A file without ``timeouts`` (every D4RL Kitchen file: its generator writes none) is cut the way D4RL's own
loaders cut it: ``qlearning_dataset`` and ``sequence_dataset`` (``d4rl/__init__.py``) end an episode on a
terminal or when its step count reaches the env's ``max_episode_steps`` (Kitchen 280), and
``qlearning_dataset``, the loader behind D4RL's, CQL's and IQL's Kitchen numbers, treats that step as a
time-out (its transition is dropped, no terminal). So by default (``--split-at-horizon``) each demo is cut
into pieces of at most ``max_episode_steps`` frames, counted from the demo's start, each piece but the last
ending in a time-out, and no episode runs longer than the eval horizon. (D4RL's loaders restart their count
at 1 after a terminal, and ``sequence_dataset`` after every cut, so some of their pieces have 279 frames; the
pieces here all have 280.)
``--no-split-at-horizon`` keeps whole demos, split on ``terminals`` only. Files with ``timeouts`` are split on
them and the option changes nothing.

Mapping (:mod:`lerobot_gralp.data.layout`):

* Adroit: ``observation.state`` = the observation vector (pen 45, door 39, hammer 46, relocate 39);
  ``action`` (24 / 28 / 26 / 30).
* Kitchen: D4RL stores 60 dims = robot qpos (9) + object qpos (21) + goal (30). gymnasium-robotics'
  FrankaKitchen-v1 gives 59 = robot qpos (9) + robot qvel (9) + object qpos (21) + object qvel (20): not
  a dimension off, a different layout. Both map to ``observation.state`` = robot qpos (9) and
  ``observation.environment_state`` = object qpos (21) (``kitchen_from_d4rl`` here, ``kitchen_from_gymnasium``
  for Minari). The goal block is constant per dataset; it is not a feature, but the subtasks it encodes
  (D4RL ``_get_task_goal``) name the task string and are recorded in ``meta/gralp.json``; an episode whose
  block names no subtask is an error unless ``--kitchen-tasks`` names them (no guessed default set).
* ``next.reward``: the file's rewards, unchanged. D4RL's Adroit files already use D4RL's reward; D4RL's
  kitchen files hold the relabelled Markovian reward (number of subtasks in their goal state on the
  frame, ``generate_kitchen_datasets.py``).
* ``next.done``: Adroit, the file's terminals (pen: the pen fell); Kitchen, True on an episode's last frame
  when all of its subtasks are complete there (``kitchen_terminal``: the state in which the eval env
  terminates), not on every demo end as D4RL's kitchen generator writes ``terminals`` (a demo that stops
  short of its subtasks ends in a time-out). Frames after the subtasks were completed are kept: the eval env
  would have ended the episode at the first such frame, so a horizon piece that starts after it begins in a
  state the eval env never shows. The Minari converter applies the same rule, so both formats mark the same frames.
* ``next.success``: ``infos/goal_achieved`` when the file has it (D4RL's ``goal_achieved`` env info);
  otherwise the feature is omitted for the whole dataset (D4RL's released Adroit and kitchen files do
  not record it).
* ``fps``: the env's control rate (Adroit 100, Kitchen 12; :mod:`lerobot_gralp.envs.d4rl_specs`).

``meta/gralp.json`` holds the env, its gymnasium-robotics id, D4RL's reference min / max scores (for the
normalized score), the horizon, the episode-end counts, the kitchen subtasks and the file's scalar
``metadata/*`` entries.

Bad input raises :class:`~lerobot_gralp.data.writer.DataError` naming the file, the key and the episode:
missing keys, ragged lengths, NaN / inf, a flag other than 0 / 1 (NaN included) in ``terminals``,
``timeouts`` or ``infos/goal_achieved``, an empty file, a wrong observation or action dimension, an
unknown env name, a truncated or corrupt hdf5, a Kitchen goal block that names no subtask.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..envs.d4rl_specs import (
    D4RL_ENVS,
    D4RL_KITCHEN_NOISE_RATIO,
    KITCHEN,
    KITCHEN_TASK_ORDER,
    adroit_task_text,
    d4rl_task,
    kitchen_task_text,
    kitchen_tasks_from_goal,
    order_kitchen_tasks,
    reference_metadata,
)
from .layout import (
    ACTION,
    ADROIT_ACTION_DIMS,
    ADROIT_OBS_DIMS,
    KITCHEN_ACTION_DIM,
    KITCHEN_D4RL_OBS_DIM,
    OBS_ENV_STATE,
    OBS_STATE,
    Layout,
    adroit_layout,
    adroit_state,
    kitchen_from_d4rl,
    kitchen_layout,
)
from .writer import DataError, DatasetSummary, Episode, check_target, reward_done_success, write_lerobot_dataset

log = logging.getLogger(__name__)

REQUIRED_KEYS: tuple[str, ...] = ("observations", "actions", "rewards", "terminals")
TIMEOUTS_KEY = "timeouts"
SUCCESS_KEY = "infos/goal_achieved"
KITCHEN_GOAL_SLICE = slice(30, 60)


@dataclass
class D4RLFile:
    """The arrays of a D4RL file that the conversion uses, validated for shape and length."""

    path: Path
    env: str
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    has_timeouts: bool
    success: np.ndarray | None
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.observations)


@dataclass(frozen=True)
class EpisodeSpan:
    start: int
    stop: int  # exclusive
    terminal: bool  # ended on a terminal (not a time-out, not the end of the file)
    unfinished: bool = False  # trailing frames with no end flag
    tasks: tuple[str, ...] = ()  # Kitchen: the subtasks of its goal block (D4RL order)


def expected_dims(env: str) -> tuple[int, int]:
    """(observation dim, action dim) a D4RL file of ``env`` has."""
    if env == KITCHEN:
        return KITCHEN_D4RL_OBS_DIM, KITCHEN_ACTION_DIM
    return ADROIT_OBS_DIMS[env], ADROIT_ACTION_DIMS[env]


def check_env_name(env: str, file=None) -> str:
    if env not in D4RL_ENVS:
        raise DataError(f"unknown env '{env}'; supported: {', '.join(D4RL_ENVS)}", file=file)
    return env


def _read_dataset(h5, key: str, path: Path) -> np.ndarray:
    import h5py

    if key not in h5:
        raise DataError("missing required key", file=path, key=key)
    node = h5[key]
    if not isinstance(node, h5py.Dataset):
        raise DataError(f"expected an array, found a {type(node).__name__}", file=path, key=key)
    try:
        return np.asarray(node[()])
    except (OSError, RuntimeError, ValueError) as e:  # h5py raises OSError on truncated data
        raise DataError(f"cannot read the array (truncated or corrupt file?): {e}", file=path, key=key) from e


def _read_metadata(h5) -> dict:
    """Scalar ``metadata/*`` entries (strings, numbers); arrays such as policy weights are skipped."""
    import h5py

    out: dict = {}
    if "metadata" not in h5 or not isinstance(h5["metadata"], h5py.Group):
        return out

    def visit(name, node):
        if isinstance(node, h5py.Dataset) and node.shape == ():
            value = node[()]
            if isinstance(value, bytes):
                value = value.decode("utf-8", "replace")
            elif isinstance(value, np.generic):
                value = value.item()
            if isinstance(value, (str, int, float, bool)):
                out[name] = value

    h5["metadata"].visititems(visit)
    return out


def _flat(arr: np.ndarray, key: str, path: Path) -> np.ndarray:
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DataError(f"expected shape (N,), got {arr.shape}", file=path, key=key)
    return arr


def read_d4rl_file(path: str | Path, env: str) -> D4RLFile:
    """Open and validate a D4RL hdf5 file of ``env``; every failure is a :class:`DataError`."""
    import h5py

    path = Path(path)
    check_env_name(env, file=path)
    if not path.is_file():
        raise DataError("no such file", file=path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"cannot open as HDF5 (truncated or corrupt file?): {e}", file=path) from e
    with h5:
        arrays = {key: _read_dataset(h5, key, path) for key in REQUIRED_KEYS}
        has_timeouts = TIMEOUTS_KEY in h5
        if has_timeouts:
            arrays[TIMEOUTS_KEY] = _read_dataset(h5, TIMEOUTS_KEY, path)
        success = _read_dataset(h5, SUCCESS_KEY, path) if SUCCESS_KEY in h5 else None
        metadata = _read_metadata(h5)

    obs = arrays["observations"]
    n = len(obs)
    if n == 0:
        raise DataError("the file holds no frames (empty episode list)", file=path, key="observations")
    obs_dim, act_dim = expected_dims(env)
    if obs.ndim != 2 or obs.shape[1] != obs_dim:
        raise DataError(
            f"'{env}' observations must have shape (N, {obs_dim}), got {obs.shape}"
            + (" (a 59-dim FrankaKitchen-v1 observation? use gralp-convert minari)" if obs.shape[-1] == 59 else ""),
            file=path, key="observations",
        )
    actions = arrays["actions"]
    if actions.ndim != 2 or actions.shape[1] != act_dim:
        raise DataError(f"wrong action dimension: '{env}' actions have {act_dim} dims, got shape {actions.shape}",
                        file=path, key="actions")
    per_step = {"actions": actions}
    for key in ("rewards", "terminals", *((TIMEOUTS_KEY,) if has_timeouts else ())):
        per_step[key] = _flat(arrays[key], key, path)
    if success is not None:
        per_step[SUCCESS_KEY] = _flat(success, SUCCESS_KEY, path)
    for key, arr in per_step.items():
        if len(arr) != n:
            raise DataError(f"ragged arrays: {len(arr)} rows but 'observations' has {n}", file=path, key=key)
    flags = {key: per_step[key] for key in ("terminals", TIMEOUTS_KEY, SUCCESS_KEY) if key in per_step}
    _check_flags(flags, path)
    timeouts = per_step[TIMEOUTS_KEY] if has_timeouts else np.zeros(n, dtype=bool)
    return D4RLFile(
        path=path,
        env=env,
        observations=obs,
        actions=actions,
        rewards=per_step["rewards"],
        terminals=per_step["terminals"] != 0,
        timeouts=timeouts != 0,
        has_timeouts=has_timeouts,
        success=None if success is None else per_step[SUCCESS_KEY] != 0,
        metadata=metadata,
    )


def _check_flags(flags: dict[str, np.ndarray], path: Path) -> None:
    """Every flag array (``terminals``, ``timeouts``, ``infos/goal_achieved``) holds only 0 / 1 (or bools).

    ``!= 0`` would turn a NaN into True (an extra episode end), so a NaN, an inf or any other value is an
    error naming the row and the episode it falls in (counted by the valid end flags before it).
    """
    valid_end = np.zeros(len(next(iter(flags.values()))), dtype=bool)
    for key in ("terminals", TIMEOUTS_KEY):
        if key in flags:
            arr = flags[key]
            valid_end |= (arr == 1) if arr.dtype != bool else arr
    for key, arr in flags.items():
        if arr.dtype == bool:
            continue
        if not np.issubdtype(arr.dtype, np.number):
            raise DataError(f"expected 0/1 flags, got dtype {arr.dtype}", file=path, key=key)
        bad = np.flatnonzero(~np.isin(arr, (0, 1)))  # NaN and inf are not in {0, 1}
        if bad.size:
            row = int(bad[0])
            episode = int(valid_end[:row].sum())
            raise DataError(f"flag value {arr[row]!r} at row {row} (expected 0 or 1); {bad.size} such rows in all",
                            file=path, key=key, episode=episode)


def horizon_timeouts(terminals: np.ndarray, horizon: int) -> np.ndarray:
    """Time-out flags that cut every run of frames between terminals into pieces of ``horizon`` frames.

    The step count restarts after each terminal; a frame that is both the ``horizon``-th of its piece and
    a terminal stays a terminal (no time-out is added there).
    """
    terminals = np.asarray(terminals, bool)
    timeouts = np.zeros_like(terminals)
    step = 0
    for i, terminal in enumerate(terminals):
        step += 1
        if terminal:
            step = 0
        elif step == horizon:
            timeouts[i] = True
            step = 0
    return timeouts


def split_episodes(terminals: np.ndarray, timeouts: np.ndarray) -> list[EpisodeSpan]:
    """Episode spans: each ends on the first frame with ``terminals`` or ``timeouts`` set.

    A frame with both set ends a terminal episode. Trailing frames with no end flag form a last,
    ``unfinished`` span that ends in a time-out.
    """
    ends = np.flatnonzero(np.asarray(terminals, bool) | np.asarray(timeouts, bool))
    spans: list[EpisodeSpan] = []
    start = 0
    for end in ends:
        spans.append(EpisodeSpan(start, int(end) + 1, bool(terminals[end])))
        start = int(end) + 1
    if start < len(terminals):
        spans.append(EpisodeSpan(start, len(terminals), False, unfinished=True))
    return spans


def _check_finite(f: D4RLFile, spans: list[EpisodeSpan]) -> None:
    starts = np.array([s.start for s in spans])
    for key, arr in (("observations", f.observations), ("actions", f.actions), ("rewards", f.rewards)):
        flat = np.asarray(arr, dtype=np.float64).reshape(len(arr), -1)
        bad = np.flatnonzero(~np.isfinite(flat).all(axis=1))
        if bad.size:
            row = int(bad[0])
            ep = int(np.searchsorted(starts, row, side="right") - 1)
            raise DataError(
                f"non-finite value (NaN/inf) at row {row} (frame {row - spans[ep].start} of the episode); "
                f"{bad.size} bad rows in all",
                file=f.path, key=key, episode=ep,
            )


def kitchen_task_names(tasks, *, file, key: str) -> tuple[str, ...]:
    """``tasks`` (names of kitchen subtasks) in D4RL's order; a :class:`DataError` naming ``key`` for an
    unknown name (shared with the Minari converter's ``--kitchen-tasks``)."""
    try:
        return order_kitchen_tasks(tasks)
    except ValueError as e:
        raise DataError(str(e), file=file, key=key) from None


def _with_kitchen_tasks(f: D4RLFile, spans: list[EpisodeSpan],
                        requested: tuple[str, ...] | None = None) -> list[EpisodeSpan]:
    """``spans`` with the subtasks each episode's goal block names (D4RL ``_get_task_goal``: every frame of a
    file holds the same block). An episode whose block names none takes ``requested`` (``--kitchen-tasks``);
    without it that is a :class:`DataError`: no guessed task set, which would score other subtasks than the
    data's at evaluation."""
    fallback = kitchen_task_names(requested, file=f.path, key="--kitchen-tasks") if requested else None
    out = []
    for i, span in enumerate(spans):
        tasks = kitchen_tasks_from_goal(f.observations[span.start, KITCHEN_GOAL_SLICE]) or fallback
        if not tasks:
            raise DataError("the goal block (observation dims 30-59) names no D4RL kitchen subtask; pass "
                            "--kitchen-tasks (e.g. --kitchen-tasks microwave kettle 'light switch' 'slide "
                            f"cabinet'; known: {', '.join(KITCHEN_TASK_ORDER)})",
                            file=f.path, key="observations", episode=i)
        out.append(dataclasses.replace(span, tasks=tasks))
    return out


def kitchen_terminal(rewards: np.ndarray, n_tasks: int) -> bool:
    """The Kitchen ``next.done`` rule, shared with the Minari converter: an episode ends in a terminal state
    when its last frame has every one of its ``n_tasks`` subtasks complete (the relabelled reward counts
    them), which is where the eval env terminates; any other end (a demo's end, a horizon cut) is a
    time-out."""
    return bool(len(rewards) and rewards[-1] >= n_tasks)


def _apply_kitchen_done_rule(f: D4RLFile, spans: list[EpisodeSpan]) -> list[EpisodeSpan]:
    return [dataclasses.replace(s, terminal=kitchen_terminal(f.rewards[s.start:s.stop], len(s.tasks))) for s in spans]


def d4rl_layout(env: str, has_success: bool) -> Layout:
    base = kitchen_layout() if env == KITCHEN else adroit_layout(env)
    return dataclasses.replace(base, has_success=has_success)


def iter_episodes(f: D4RLFile, spans: list[EpisodeSpan]) -> Iterator[Episode]:
    """LeRobot episodes of ``f``, one per span, through the shared layout."""
    for i, span in enumerate(spans):
        sl = slice(span.start, span.stop)
        if f.env == KITCHEN:
            state, env_state = kitchen_from_d4rl(f.observations[sl])
            frames = {OBS_STATE: state, OBS_ENV_STATE: env_state}
            task = kitchen_task_text(span.tasks)
        else:
            frames = {OBS_STATE: adroit_state(f.observations[sl], f.env)}
            task = adroit_task_text(f.env)
        frames[ACTION] = np.asarray(f.actions[sl], dtype=np.float32)
        success = None if f.success is None else f.success[sl]
        frames.update(reward_done_success(f.rewards[sl], span.terminal, success))
        yield Episode(frames=frames, task=task, source_id=i)


def gralp_metadata(f: D4RLFile, spans: list[EpisodeSpan], split_at_horizon: int | None = None) -> dict:
    meta = {
        "source_format": "d4rl_hdf5",
        "source_file": str(f.path.resolve()),
        **reference_metadata(f.env),
        "reward_convention": "d4rl (rewards as stored in the file)",
        "episode_ends": {
            "terminal": sum(s.terminal for s in spans),
            "timeout": sum((not s.terminal) and (not s.unfinished) for s in spans),
            "unfinished_kept_as_timeout": sum(s.unfinished for s in spans),
        },
        "file_has_timeouts": f.has_timeouts,
        "split_at_horizon": split_at_horizon,
        "has_success": f.success is not None,
        "source_metadata": f.metadata,
    }
    if f.env == KITCHEN:
        sets = sorted({s.tasks for s in spans})
        meta["kitchen_tasks"] = list(sets[0]) if len(sets) == 1 else [list(s) for s in sets]
        meta["observation_noise"] = {"robot": D4RL_KITCHEN_NOISE_RATIO, "object": D4RL_KITCHEN_NOISE_RATIO,
                                     "from": "D4RL's kitchen env (robot_noise_ratio 0.1 on robot and object joints)"}
    return meta


def convert(file: str | Path, env: str, *, repo_id: str, root: str | Path, overwrite: bool = False,
            split_at_horizon: bool = True, kitchen_tasks: tuple[str, ...] | None = None) -> DatasetSummary:
    """Convert a D4RL hdf5 file to a LeRobotDataset at ``root`` (atomically).

    ``split_at_horizon``: for a file without ``timeouts``, cut episodes at the env's ``max_episode_steps``
    as D4RL's loaders do (the module docstring); ignored when the file has ``timeouts``.
    ``kitchen_tasks``: the subtasks of Kitchen episodes whose goal block names none (else a DataError).
    """
    check_target(root, overwrite)
    f = read_d4rl_file(file, env)
    spec = d4rl_task(env)
    horizon = spec.max_episode_steps if split_at_horizon and not f.has_timeouts else None
    timeouts = horizon_timeouts(f.terminals, horizon) if horizon else f.timeouts
    spans = split_episodes(f.terminals, timeouts)
    _check_finite(f, spans)
    if env == KITCHEN:
        spans = _apply_kitchen_done_rule(f, _with_kitchen_tasks(f, spans, kitchen_tasks))
    if spans[-1].unfinished:
        log.warning(
            "%s: the last %d frames have no terminal/timeout flag; kept as an episode ending in a time-out",
            f.path, spans[-1].stop - spans[-1].start,
        )
    if not f.has_timeouts:
        log.warning("%s: no 'timeouts' key; episodes split on 'terminals'%s", f.path,
                    f" and every {horizon} steps (D4RL's max_episode_steps; --no-split-at-horizon keeps whole demos)"
                    if horizon else " only (--no-split-at-horizon)")
    summary = write_lerobot_dataset(
        iter_episodes(f, spans),
        repo_id=repo_id,
        root=root,
        fps=spec.fps,
        layout=d4rl_layout(env, f.success is not None),
        overwrite=overwrite,
        robot_type="adroit_hand" if spec.suite == "adroit" else "franka_panda",
        gralp_meta=gralp_metadata(f, spans, horizon),
        source=f.path,
        total=len(spans),
        desc=f"d4rl {env}",
    )
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="D4RL dataset file (.hdf5)")
    parser.add_argument("--env", required=True, help=f"the D4RL env of the file: {'|'.join(D4RL_ENVS)}")
    parser.add_argument("--split-at-horizon", action=argparse.BooleanOptionalAction, default=True,
                        help="for a file without 'timeouts' (D4RL Kitchen), end an episode every max_episode_steps "
                             "frames (Kitchen 280) as D4RL's qlearning_dataset does (default); "
                             "--no-split-at-horizon keeps whole demos")
    parser.add_argument("--kitchen-tasks", nargs="+", default=None, metavar="TASK",
                        help="Kitchen: the subtasks of episodes whose goal block names none (otherwise an error)")


def run(args: argparse.Namespace) -> DatasetSummary:
    return convert(args.file, args.env, repo_id=args.repo_id, root=args.root, overwrite=args.overwrite,
                   split_at_horizon=args.split_at_horizon, kitchen_tasks=args.kitchen_tasks)
