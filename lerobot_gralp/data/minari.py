"""``gralp-convert minari DATASET_DIR``: a local Minari dataset (Adroit, Kitchen, PointMaze, any) -> LeRobotDataset v3.

Input: a Minari dataset already on disk, read with the ``minari`` package and never downloaded:
``DATASET_DIR`` is ``<root>/<namespace>/<env>/<name>-vN`` (the folder holding ``data/metadata.json`` and
``data/main_data.hdf5``) or that ``data/`` folder itself. No ``MINARI_DATASETS_PATH`` is needed: the
folder is opened directly with ``minari.MinariDataset``.

Env: ``--env`` when given, else inferred from the dataset's ``env_spec`` id
(``AdroitHand{Pen,Door,Hammer,Relocate}-v1|v2`` -> pen / door / hammer / relocate, ``FrankaKitchen-v1`` ->
kitchen, ``PointMaze_{UMaze,Medium,Large}*-v3`` and the collector's ``gralp/PointMaze_*-v0`` -> pointmaze), else
from the dataset id (``D4RL/pen/human-v2``, ``pen-human-v1``, ``D4RL/pointmaze/medium-v2``), else ``generic``.

Mapping (:mod:`lerobot_gralp.data.layout`), episodes in the dataset's order, one LeRobot frame per step
``t`` = (observation ``t``, action ``t``, reward ``t``): Minari stores T+1 observations per episode; the
last (after the final step) has no action and is not a frame.

* Adroit (flat observations): ``observation.state`` = the observation vector.
* Kitchen (dict observations): ``observation["observation"]`` is FrankaKitchen-v1's 59-dim vector (robot
  qpos 9, robot qvel 9, object qpos 21, object qvel 20), split by ``kitchen_from_gymnasium`` into
  ``observation.state`` (robot qpos) and ``observation.environment_state`` (object qpos). The subtasks
  (``desired_goal`` keys, else the env spec's ``tasks_to_complete`` or FrankaKitchen-v1's default of all
  seven) name the task string and are recorded in ``meta/gralp.json``; when neither the observation space
  nor the env spec says, the command refuses and asks for ``--kitchen-tasks``.
* ``next.done``: Adroit, True on the last frame when the episode *terminated* (not truncated); Kitchen made
  with ``remove_task_when_completed=False`` (Minari's D4RL kitchen datasets: the reward counts the subtasks
  complete on the frame, as D4RL's), True on the last frame when all of the dataset's subtasks are complete
  there, the D4RL converter's rule (:func:`lerobot_gralp.data.d4rl.kitchen_terminal`); with FrankaKitchen-v1's
  default ``True`` (the reward counts new completions), the recorded ``terminations``.
* ``next.success``: ``infos["success"]`` (gymnasium-robotics' Adroit step info) when the dataset recorded
  it, else the feature is omitted.
* ``next.reward``: converted to **D4RL's reward convention**, the one the ``adroit`` eval env and D4RL's
  reference scores use. gymnasium-robotics' ``AdroitHand{Door,Hammer,Relocate}-v1`` in releases 1.2.1 -
  1.4.2 add ``+0.1 * |palm - object|`` where D4RL (and gymnasium-robotics 1.2.0) subtract it
  (gymnasium-robotics PR #220, fixed in the ``-v2`` envs). Minari's D4RL Adroit datasets use the ``-v1`` ids
  and were recreated by replaying D4RL's states through ``reset(options={"initial_state_dict": ...})``
  (Farama's minari-dataset-generation-scripts), which first shipped in 1.2.1 together with the flipped
  sign; but a ``-v1`` dataset made with gymnasium-robotics 1.2.0 carries D4RL's sign, and a Minari dataset
  does not record which release made it. So the convention is read only where it is certain: a ``-v2`` env
  id is D4RL's, and a ``-v1`` env id whose ``requirements`` allow only gymnasium-robotics >= 1.2.1 (e.g.
  ``gymnasium-robotics>=1.2.3``) is flipped, only releases below it D4RL's. Otherwise the command refuses and asks for
  ``--source-reward d4rl|gymnasium``; the convention applied (and from what) is recorded in
  ``meta/gralp.json`` (``source_reward_convention``, ``source_reward_from``). The distance is part of the
  next observation (door: ``palm - handle`` = obs[-4:-1]; relocate: ``palm - ball`` = obs[-9:-6]; hammer:
  ``palm`` = obs[33:36], ``hammer`` = obs[36:39]), so the D4RL reward is ``r - 0.2 * |d(obs[t+1])|``
  exactly. Pen's and Kitchen's rewards already match D4RL's.
  Kitchen rewards are kept (Minari's kitchen datasets use the same Markovian subtask count as D4RL's).

PointMaze and any other env (``generic``): spaces must be Box or Dict of Box. Observations follow the Dict rule of
:mod:`lerobot_gralp.data.layout` (:func:`~lerobot_gralp.data.layout.dict_observation_keys`: ``observation`` ->
``observation.state``; ``achieved_goal``, ``desired_goal``, then the other entries alphabetically ->
``observation.environment_state``; a Box observation is ``observation.state``), and the keys with their shapes are
recorded in ``meta/gralp.json`` (``observation_keys``). Rewards are kept as recorded; ``next.done`` is True on the
last frame of an episode that *terminated* (Adroit's rule); ``next.success`` is ``infos["success"]`` (or
``infos["is_success"]``) when recorded. PointMaze must have gymnasium-robotics' keys and shapes (``observation``
4, ``achieved_goal`` 2, ``desired_goal`` 2; action 2): the layout of the ``pointmaze`` eval env; fps 100. A generic
dataset's fps is ``--fps``, else the ``render_fps`` of its env (a MuJoCo env's control rate), when the env can be
made here; else the command asks for ``--fps``.

Errors (:class:`~lerobot_gralp.data.writer.DataError`, naming file, key and episode): not a Minari
folder, unreadable metadata or hdf5, unknown env, ragged episode arrays, NaN / inf, empty episodes, wrong
observation or action dimension, a sparse-reward dataset, spaces other than Box / Dict of Box.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..envs.d4rl_specs import (
    ADROIT_TASKS,
    D4RL_ENVS,
    GYMNASIUM_KITCHEN_NOISE_RATIOS,
    KITCHEN,
    KITCHEN_TASK_ORDER,
    adroit_task_text,
    d4rl_task,
    kitchen_task_text,
    reference_metadata,
)
from ..envs.maze import task_text
from ..envs.pointmaze_env import FPS as POINTMAZE_FPS
from .d4rl import kitchen_task_names, kitchen_terminal
from .layout import (
    ACTION,
    ADROIT_ACTION_DIMS,
    ADROIT_OBS_DIMS,
    KITCHEN_ACTION_DIM,
    KITCHEN_GYMNASIUM_OBS_DIM,
    OBS_ENV_STATE,
    OBS_STATE,
    POINTMAZE_ACTION_DIM,
    Layout,
    adroit_layout,
    adroit_state,
    dict_observation_keys,
    flatten_dict_observation,
    kitchen_from_gymnasium,
    kitchen_layout,
)
from .writer import DataError, DatasetSummary, Episode, check_target, reward_done_success, write_lerobot_dataset

log = logging.getLogger(__name__)

_ADROIT_ID = re.compile(r"^AdroitHand(Pen|Door|Hammer|Relocate)(Sparse)?-v(\d+)$")
_KITCHEN_ID = re.compile(r"^FrankaKitchen-v(\d+)$")
_POINTMAZE_ID = re.compile(r"^(?:gralp/)?PointMaze_(UMaze|Medium|Large)\w*-v(\d+)$")
POINTMAZE, GENERIC = "pointmaze", "generic"
#: every --env value: the D4RL envs (their D4RL layouts and reward conventions), pointmaze, and generic
ENVS: tuple[str, ...] = (*D4RL_ENVS, POINTMAZE, GENERIC)
SUCCESS_INFO = "success"
#: source reward conventions --source-reward accepts
REWARD_CONVENTIONS = ("auto", "d4rl", "gymnasium")
#: the Adroit envs whose gymnasium-robotics -v1 reward flipped the hand-to-object term's sign
FLIPPED_REWARD_ENVS = ("door", "hammer", "relocate")
#: the first gymnasium-robotics release with the flipped -v1 reward (PR #220)
FLIPPED_SINCE = (1, 2, 1)


def resolve_data_dir(dataset_dir: str | Path) -> Path:
    """The ``data/`` folder of a Minari dataset given the dataset folder or the data folder."""
    d = Path(dataset_dir)
    if not d.exists():
        raise DataError("no such folder", file=d)
    for candidate in (d / "data", d):
        if (candidate / "metadata.json").is_file():
            return candidate
    raise DataError("not a Minari dataset folder (expected data/metadata.json and data/main_data.hdf5)", file=d)


def load_dataset(data_dir: Path):
    """``minari.MinariDataset`` of a local ``data/`` folder; unreadable files become a DataError."""
    import minari

    try:
        return minari.MinariDataset(data_dir)
    except (OSError, KeyError, TypeError, ValueError) as e:  # h5py: OSError; metadata.json: JSON / key / type errors
        raise DataError(f"cannot read the Minari dataset (unreadable metadata.json or data file): "
                        f"{type(e).__name__}: {e}", file=data_dir) from e


def infer_env(env_spec_id: str | None, dataset_id: str | None, *, file=None) -> tuple[str, int | None]:
    """(env, gymnasium env version or None) from a Minari env_spec id, else from the dataset id, else
    (``generic``, None)."""
    if env_spec_id:
        m = _ADROIT_ID.match(env_spec_id)
        if m:
            if m.group(2):
                raise DataError(
                    f"'{env_spec_id}' is the sparse-reward Adroit env: its rewards cannot be mapped to D4RL's "
                    "dense reward, so the D4RL scores would not apply", file=file, key="env_spec",
                )
            return m.group(1).lower(), int(m.group(3))
        m = _KITCHEN_ID.match(env_spec_id)
        if m:
            return KITCHEN, int(m.group(1))
        m = _POINTMAZE_ID.match(env_spec_id)
        if m:
            return POINTMAZE, int(m.group(2))
    if dataset_id:
        for token in re.split(r"[/\-]", dataset_id):
            if token in (*D4RL_ENVS, POINTMAZE):
                return token, None
    return GENERIC, None


def check_dense_reward(spec, *, file=None) -> None:
    """Refuse sparse-reward Adroit data (an ``AdroitHand*Sparse`` id or ``reward_type="sparse"``), whatever
    ``--env`` says: its rewards cannot be mapped to D4RL's dense reward."""
    m = _ADROIT_ID.match((spec.id or "") if spec is not None else "")
    if m is None:  # other envs' sparse rewards (PointMaze's) are what they are: kept as recorded
        return
    sparse = bool(m.group(2)) or str((spec.kwargs or {}).get("reward_type", "dense")).lower() == "sparse"
    if sparse:
        raise DataError(f"'{spec.id}' with reward_type {(spec.kwargs or {}).get('reward_type', 'sparse')!r} is "
                        "sparse-reward Adroit data: its rewards cannot be mapped to D4RL's dense reward, so the "
                        "D4RL scores would not apply", file=file, key="env_spec")


def env_spec_version(env_spec_id: str | None) -> int | None:
    """The ``-vN`` of a gymnasium env id (None when there is no id or no version)."""
    m = re.search(r"-v(\d+)$", env_spec_id or "")
    return int(m.group(1)) if m else None


def gymnasium_robotics_flipped(requirements) -> bool | None:
    """Whether a Minari dataset's ``requirements`` (pip specifiers) allow only gymnasium-robotics releases with
    the flipped -v1 reward (True: all >= 1.2.1), only releases without it (False: all < 1.2.1), or both or
    none are named (None)."""
    from packaging.requirements import InvalidRequirement, Requirement
    from packaging.version import Version

    if isinstance(requirements, str):
        requirements = [requirements]
    for text in requirements or ():
        try:
            req = Requirement(str(text))
        except InvalidRequirement:
            continue
        if req.name.replace("_", "-").lower() != "gymnasium-robotics" or not req.specifier:
            continue
        since = Version(".".join(map(str, FLIPPED_SINCE)))
        below = [Version(v) for v in ("1.0.0", "1.1.0", "1.2.0", "1.2.0.post1")]
        above = [v for v in (Version(f"1.{m}.{p}") for m in range(2, 10) for p in range(10)) if v >= since]
        above.append(Version("2.0.0"))
        allows_below = any(req.specifier.contains(v, prereleases=True) for v in below)
        allows_above = any(req.specifier.contains(v, prereleases=True) for v in above)
        if allows_above and not allows_below:
            return True
        if allows_below and not allows_above:
            return False
        return None
    return None


def source_reward_convention(env: str, env_version: int | None, requested: str, *,
                             flipped: bool | None = None, requirement: str = "", env_spec_id: str | None = None,
                             file=None) -> tuple[str, str]:
    """(convention, what it was read from) of the dataset's rewards; convention ``d4rl`` or ``gymnasium``.

    Read only where certain (the module docstring); a door / hammer / relocate dataset whose convention
    cannot be read needs ``requested`` = ``d4rl`` or ``gymnasium``, else a :class:`DataError`.
    """
    if requested not in REWARD_CONVENTIONS:
        raise DataError(f"--source-reward must be one of {REWARD_CONVENTIONS}, got {requested!r}", file=file)
    if env not in FLIPPED_REWARD_ENVS:
        return "d4rl", f"{env}: gymnasium-robotics' reward equals D4RL's"
    if requested != "auto":
        return requested, "--source-reward"
    if env_version is not None and env_version >= 2:
        return "d4rl", f"env id {env_spec_id} (-v2 and later use D4RL's reward)"
    if env_version == 1 and flipped is not None:
        return ("gymnasium" if flipped else "d4rl"), f"env id {env_spec_id} and requirement {requirement}"
    raise DataError(
        f"cannot tell the reward convention of this {env} dataset (env id {env_spec_id!r}, and its requirements do "
        "not confine gymnasium-robotics to one side of 1.2.1): gymnasium-robotics 1.2.1 and later flip the sign of the "
        "hand-to-object term of AdroitHand{Door,Hammer,Relocate}-v1, 1.2.0 does not. Pass --source-reward "
        "gymnasium (made with gymnasium-robotics >= 1.2.1, as Minari's D4RL Adroit datasets are) or "
        "--source-reward d4rl (rewards already in D4RL's convention)",
        file=file, key="env_spec",
    )


def hand_to_object_distance(env: str, observations: np.ndarray) -> np.ndarray:
    """|palm - handle/hammer/ball| read from Adroit observations (N, obs_dim) of door / hammer / relocate."""
    obs = np.asarray(observations, dtype=np.float64)
    if env == "door":
        d = obs[:, -4:-1]  # palm_pos - handle_pos
    elif env == "relocate":
        d = obs[:, -9:-6]  # palm_pos - obj_pos
    elif env == "hammer":
        d = obs[:, 33:36] - obs[:, 36:39]  # palm_pos - obj_pos
    else:
        raise ValueError(f"no hand-to-object term for '{env}'")
    return np.linalg.norm(d, axis=-1)


def to_d4rl_reward(env: str, rewards: np.ndarray, next_observations: np.ndarray, convention: str) -> np.ndarray:
    """Rewards in D4RL's convention: gymnasium-robotics-v1 door / hammer / relocate rewards minus 0.2 |d|."""
    rewards = np.asarray(rewards, dtype=np.float64)
    if convention == "d4rl":
        return rewards
    if convention != "gymnasium":
        raise ValueError(f"unknown reward convention {convention!r}")
    return rewards - 0.2 * hand_to_object_distance(env, next_observations)


def _kitchen_tasks(dataset, requested: tuple[str, ...] | None = None, *, file=None) -> tuple[str, ...]:
    """The subtasks of a kitchen dataset: ``requested`` (``--kitchen-tasks``), else the observation space's
    ``desired_goal`` keys, else the env spec's ``tasks_to_complete`` (FrankaKitchen-v1's default when the
    spec gives none: all seven); a :class:`DataError` when neither the space nor the spec says."""
    if requested:
        return kitchen_task_names(requested, file=file, key="--kitchen-tasks")
    space = dataset.observation_space
    spaces = getattr(space, "spaces", None)
    if spaces is not None and "desired_goal" in spaces and hasattr(spaces["desired_goal"], "spaces"):
        return kitchen_task_names(spaces["desired_goal"].spaces.keys(), file=file, key="observation_space")
    spec = dataset.env_spec
    if spec is not None and _KITCHEN_ID.match(spec.id or ""):
        tasks = (spec.kwargs or {}).get("tasks_to_complete")
        return kitchen_task_names(tasks if tasks else KITCHEN_TASK_ORDER, file=file, key="env_spec")
    raise DataError("cannot read the kitchen task set: the observation space has no 'desired_goal' dict and there "
                    "is no FrankaKitchen env spec; pass --kitchen-tasks (e.g. --kitchen-tasks microwave kettle "
                    f"'light switch' 'slide cabinet'; known: {', '.join(KITCHEN_TASK_ORDER)})",
                    file=file, key="observation_space")


def _kitchen_noise(spec) -> dict:
    """The observation-noise ratios a FrankaKitchen-v1 dataset was made with: its env spec's, else the env's
    defaults (gymnasium-robotics: robot 0.01, object 0.0005)."""
    kwargs = (spec.kwargs or {}) if spec is not None else {}
    robot, obj = GYMNASIUM_KITCHEN_NOISE_RATIOS
    given = {k: kwargs[k] for k in ("robot_noise_ratio", "object_noise_ratio") if k in kwargs}
    return {"robot": float(given.get("robot_noise_ratio", robot)),
            "object": float(given.get("object_noise_ratio", obj)),
            "from": "the env spec's kwargs" if given else "FrankaKitchen-v1's defaults (the env spec gives none)"}


class _EpisodeReader:
    """Validates one Minari episode and maps it to a LeRobot :class:`Episode`."""

    def __init__(self, env: str, data_file: Path, convention: str, has_success: bool, task: str,
                 tasks: tuple[str, ...] = (), markovian_kitchen_reward: bool = True):
        self.env, self.file, self.convention, self.has_success, self.task, self.tasks = (
            env, data_file, convention, has_success, task, tasks,
        )
        self.markovian_kitchen_reward = markovian_kitchen_reward
        if env == KITCHEN:
            self.obs_dim, self.act_dim = KITCHEN_GYMNASIUM_OBS_DIM, KITCHEN_ACTION_DIM
        else:
            self.obs_dim, self.act_dim = ADROIT_OBS_DIMS[env], ADROIT_ACTION_DIMS[env]

    def _err(self, message: str, key: str, ep) -> DataError:
        return DataError(message, file=self.file, key=key, episode=ep)

    def observations(self, ep) -> np.ndarray:
        obs = ep.observations
        key = "observations"
        if self.env == KITCHEN:
            if not isinstance(obs, dict) or "observation" not in obs:
                raise self._err("kitchen observations must be a dict with an 'observation' entry", key, ep.id)
            obs, key = obs["observation"], "observations/observation"
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise self._err(f"'{self.env}' observations must have shape (T+1, {self.obs_dim}), got {obs.shape}",
                            key, ep.id)
        return obs

    def success(self, ep, n: int) -> np.ndarray | None:
        if not self.has_success:
            return None
        infos = ep.infos or {}
        if SUCCESS_INFO not in infos:
            raise self._err("infos/success is missing here but present in the first episode", "infos/success", ep.id)
        s = np.asarray(infos[SUCCESS_INFO]).reshape(-1)
        if len(s) == n + 1:  # Minari records the reset info too
            s = s[1:]
        if len(s) != n:
            raise self._err(f"ragged episode: {len(s)} success flags for {n} steps", "infos/success", ep.id)
        return s != 0

    def episode(self, ep) -> Episode:
        rewards = np.asarray(ep.rewards, dtype=np.float64).reshape(-1)
        n = len(rewards)
        if n == 0:
            raise self._err("empty episode (0 steps)", "rewards", ep.id)
        obs = self.observations(ep)
        actions = np.asarray(ep.actions)
        terminations = np.asarray(ep.terminations).reshape(-1)
        truncations = np.asarray(ep.truncations).reshape(-1)
        obs_key = "observations/observation" if self.env == KITCHEN else "observations"
        lengths = {obs_key: (len(obs), n + 1), "actions": (len(actions), n),
                   "terminations": (len(terminations), n), "truncations": (len(truncations), n)}
        for key, (got, want) in lengths.items():
            if got != want:
                raise self._err(f"ragged episode: {got} rows, expected {want} for {n} steps", key, ep.id)
        if actions.ndim != 2 or actions.shape[1] != self.act_dim:
            raise self._err(f"wrong action dimension: '{self.env}' actions have {self.act_dim} dims, got shape "
                            f"{actions.shape}", "actions", ep.id)
        for key, arr in ((obs_key, obs), ("actions", actions), ("rewards", rewards)):
            flat = np.asarray(arr, dtype=np.float64).reshape(len(arr), -1)
            bad = np.flatnonzero(~np.isfinite(flat).all(axis=1))
            if bad.size:
                raise self._err(f"non-finite value (NaN/inf) at step {int(bad[0])}", key, ep.id)
        if self.env == KITCHEN:
            state, env_state = kitchen_from_gymnasium(obs[:-1])
            frames = {OBS_STATE: state, OBS_ENV_STATE: env_state}
        else:
            frames = {OBS_STATE: adroit_state(obs[:-1], self.env)}
            rewards = to_d4rl_reward(self.env, rewards, obs[1:], self.convention) if self.env in (
                "door", "hammer", "relocate") else rewards
        frames[ACTION] = actions.astype(np.float32)
        if self.env == KITCHEN and self.markovian_kitchen_reward:
            terminal = kitchen_terminal(rewards, len(self.tasks))
        else:  # Adroit; FrankaKitchen-v1 removing completed tasks (its reward counts new completions only)
            terminal = bool(terminations[-1])
        frames.update(reward_done_success(rewards, terminal, self.success(ep, n)))
        return Episode(frames=frames, task=self.task, source_id=ep.id)


def minari_layout(env: str, has_success: bool) -> Layout:
    base = kitchen_layout() if env == KITCHEN else adroit_layout(env)
    return dataclasses.replace(base, has_success=has_success)


def convert(
    dataset_dir: str | Path,
    *,
    repo_id: str,
    root: str | Path,
    env: str | None = None,
    source_reward: str = "auto",
    kitchen_tasks: tuple[str, ...] | None = None,
    fps: int | None = None,
    overwrite: bool = False,
) -> DatasetSummary:
    """Convert a local Minari dataset to a LeRobotDataset at ``root`` (atomically)."""
    check_target(root, overwrite)
    data_dir = resolve_data_dir(dataset_dir)
    data_file = data_dir / "main_data.hdf5"
    meta_file = data_dir / "metadata.json"
    dataset = load_dataset(data_dir)
    spec_id = dataset.env_spec.id if dataset.env_spec is not None else None
    check_dense_reward(dataset.env_spec, file=meta_file)
    if env is None:
        env, version = infer_env(spec_id, dataset.id, file=meta_file)
    elif env not in ENVS:
        raise DataError(f"unknown env '{env}'; supported: {', '.join(ENVS)}", file=data_dir)
    else:
        # from the env spec only: the dataset id can be anything
        inferred, inferred_version = infer_env(spec_id, None, file=meta_file)
        if env != GENERIC and inferred not in (GENERIC, env):
            raise DataError(f"--env {env} disagrees with the dataset's env spec {spec_id!r} ({inferred})",
                            file=meta_file, key="env_spec")
        # the spec's -vN is the env's version only where the spec is that env's (another env's -v3 says nothing
        # about an Adroit reward convention)
        version = inferred_version if inferred == env else None
    n_episodes = dataset.total_episodes
    if n_episodes == 0:
        raise DataError("the dataset holds no episodes", file=data_file)
    try:
        first = next(dataset.iterate_episodes([dataset.episode_indices[0]]))
    except (OSError, KeyError) as e:  # h5py: OSError on a truncated or corrupt file, KeyError on a missing array
        raise DataError(f"cannot read episodes (truncated or corrupt file?): {type(e).__name__}: {e}",
                        file=data_file) from e
    if fps is not None and env != GENERIC:
        raise DataError(f"--fps sets the frame rate of generic datasets only; {env}'s is fixed", file=meta_file)
    if env in (POINTMAZE, GENERIC):
        return _convert_dict_or_box(dataset, env, first, data_dir, repo_id=repo_id, root=root, fps=fps,
                                    overwrite=overwrite)
    has_success = env in ADROIT_TASKS and SUCCESS_INFO in (first.infos or {})
    requirements = dataset.storage.metadata.get("requirements")
    convention, convention_from = source_reward_convention(
        env, version, source_reward, flipped=gymnasium_robotics_flipped(requirements),
        requirement=f"requirements {requirements!r}", env_spec_id=spec_id, file=meta_file)
    tasks = _kitchen_tasks(dataset, kitchen_tasks, file=meta_file) if env == KITCHEN else ()
    task = kitchen_task_text(tasks) if env == KITCHEN else adroit_task_text(env)
    spec_kwargs = (dataset.env_spec.kwargs or {}) if dataset.env_spec is not None else {}
    markovian = not bool(spec_kwargs.get("remove_task_when_completed", True))  # FrankaKitchen-v1's default: True
    reader = _EpisodeReader(env, data_file, convention, has_success, task, tasks, markovian)

    spec = d4rl_task(env)
    meta = {
        "source_format": "minari",
        "source_dir": str(data_dir.parent.resolve()),
        "dataset_id": dataset.id,
        "env_spec_id": spec_id,
        "minari_version": dataset.minari_version,
        **reference_metadata(env),
        "reward_convention": "d4rl",
        "source_reward_convention": convention,
        "source_reward_from": convention_from,
        "has_success": has_success,
        "minari_ref_scores": {
            k: dataset.storage.metadata[k] for k in ("ref_min_score", "ref_max_score")
            if k in dataset.storage.metadata
        },
    }
    if env == KITCHEN:
        meta["kitchen_tasks"] = list(tasks)
        meta["observation_noise"] = _kitchen_noise(dataset.env_spec)
        meta["kitchen_reward"] = ("subtasks complete on the frame (remove_task_when_completed=False, as D4RL's)"
                                  if markovian else "subtasks newly completed on the step "
                                  "(remove_task_when_completed=True: not D4RL's reward; next.done from terminations)")
    if convention != "d4rl":
        log.info("%s: rewards of %s are gymnasium-robotics v1's (%s); converted to D4RL's convention",
                 data_dir, spec_id or env, convention_from)
    return write_lerobot_dataset(
        _episodes(dataset, reader, data_file),
        repo_id=repo_id,
        root=root,
        fps=spec.fps,
        layout=minari_layout(env, has_success),
        overwrite=overwrite,
        robot_type="adroit_hand" if spec.suite == "adroit" else "franka_panda",
        gralp_meta=meta,
        source=data_file,
        total=n_episodes,
        desc=f"minari {env}",
    )


def _episodes(dataset, reader, data_file: Path) -> Iterator[Episode]:
    """``reader.episode`` of every episode, in the dataset's order; unreadable data becomes a DataError."""
    it = dataset.iterate_episodes()
    while True:
        try:
            ep = next(it)
        except StopIteration:
            return
        except (OSError, KeyError) as e:
            raise DataError(f"cannot read an episode (truncated or corrupt file?): {type(e).__name__}: {e}",
                            file=data_file) from e
        yield reader.episode(ep)


def _box_shape(space, *, file, key: str) -> tuple[int, ...]:
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Box):
        raise DataError(f"only Box spaces (or a Dict of Box observations) can be converted, got "
                        f"{type(space).__name__} {space}", file=file, key=key)
    return tuple(int(d) for d in space.shape)


def observation_keys(space, *, file=None) -> dict[str, list]:
    """``{"observation.state": [[key, shape], ...], "observation.environment_state": [...]}`` of a Box (key None)
    or Dict-of-Box observation space, in concatenation order
    (:func:`~lerobot_gralp.data.layout.dict_observation_keys`)."""
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Dict):
        return {OBS_STATE: [[None, list(_box_shape(space, file=file, key="observation_space"))]],
                OBS_ENV_STATE: []}
    shapes = {k: list(_box_shape(sub, file=file, key=f"observation_space/{k}")) for k, sub in space.spaces.items()}
    state_keys, env_keys = dict_observation_keys(shapes)
    return {OBS_STATE: [[k, shapes[k]] for k in state_keys], OBS_ENV_STATE: [[k, shapes[k]] for k in env_keys]}


def _flat_dim(entries: list) -> int:
    return int(sum(np.prod(shape, dtype=int) for _, shape in entries))


class _DictOrBoxReader:
    """Validates one episode of a Box / Dict-of-Box Minari dataset and maps it by the Dict rule."""

    def __init__(self, keys: dict[str, list], action_shape: tuple[int, ...], data_file: Path, task: str,
                 success_key: str | None):
        self.keys, self.action_shape, self.file, self.task, self.success_key = (
            keys, action_shape, data_file, task, success_key)

    def _err(self, message: str, key: str, ep) -> DataError:
        return DataError(message, file=self.file, key=key, episode=ep)

    def _observations(self, ep, n: int) -> dict[str, np.ndarray]:
        obs = ep.observations
        entries = self.keys[OBS_STATE] + self.keys[OBS_ENV_STATE]
        if entries[0][0] is None:
            obs = {None: obs}
        elif not isinstance(obs, dict):
            raise self._err("observations must be a dict (the observation space is a Dict)", "observations", ep.id)
        out = {}
        for key, shape in entries:
            name = "observations" if key is None else f"observations/{key}"
            if key not in obs:
                raise self._err("missing observation entry", name, ep.id)
            arr = np.asarray(obs[key])
            if arr.shape != (n + 1, *shape):
                raise self._err(f"expected shape {(n + 1, *shape)} (T+1 observations for {n} steps), got {arr.shape}",
                                name, ep.id)
            bad = np.flatnonzero(~np.isfinite(arr.reshape(n + 1, -1).astype(np.float64)).all(axis=1))
            if bad.size:
                raise self._err(f"non-finite value (NaN/inf) at step {int(bad[0])}", name, ep.id)
            out[key] = arr[:-1]  # the observation after the last step is not a frame
        return out

    def episode(self, ep) -> Episode:
        rewards = np.asarray(ep.rewards, dtype=np.float64).reshape(-1)
        n = len(rewards)
        if n == 0:
            raise self._err("empty episode (0 steps)", "rewards", ep.id)
        obs = self._observations(ep, n)
        actions = np.asarray(ep.actions)
        terminations = np.asarray(ep.terminations).reshape(-1)
        if actions.shape != (n, *self.action_shape):
            raise self._err(f"expected shape {(n, *self.action_shape)}, got {actions.shape}", "actions", ep.id)
        if len(terminations) != n:
            raise self._err(f"ragged episode: {len(terminations)} rows, expected {n}", "terminations", ep.id)
        for key, arr in (("actions", actions), ("rewards", rewards)):
            bad = np.flatnonzero(~np.isfinite(np.asarray(arr, dtype=np.float64).reshape(n, -1)).all(axis=1))
            if bad.size:
                raise self._err(f"non-finite value (NaN/inf) at step {int(bad[0])}", key, ep.id)
        if None in obs:
            state, env_state = obs[None].reshape(n, -1).astype(np.float32), None
        else:
            state, env_state = flatten_dict_observation(obs, batch_dims=1)
        frames = {OBS_STATE: state, ACTION: actions.reshape(n, -1).astype(np.float32)}
        if env_state is not None:
            frames[OBS_ENV_STATE] = env_state
        success = None
        if self.success_key is not None:
            infos = ep.infos or {}
            if self.success_key not in infos:
                raise self._err(f"infos/{self.success_key} is missing here but present in the first episode",
                                f"infos/{self.success_key}", ep.id)
            success = np.asarray(infos[self.success_key]).reshape(-1)
            success = success[1:] if len(success) == n + 1 else success  # Minari records the reset's info too
            if len(success) != n:
                raise self._err(f"ragged episode: {len(success)} flags for {n} steps", f"infos/{self.success_key}",
                                ep.id)
            success = success != 0
        frames.update(reward_done_success(rewards, bool(terminations[-1]), success))
        return Episode(frames=frames, task=self.task, source_id=ep.id)


def _generic_fps(dataset, fps: int | None, *, file) -> tuple[int, str]:
    """(fps, where it was read) of a generic dataset: ``--fps``, else its env's ``render_fps``."""
    if fps is not None:
        if fps < 1:
            raise DataError(f"--fps must be >= 1, got {fps}", file=file)
        return int(fps), "--fps"
    spec_id = dataset.env_spec.id if dataset.env_spec is not None else None
    try:
        env = dataset.recover_environment()
        rate = env.unwrapped.metadata.get("render_fps")
        env.close()
    except Exception as e:  # any env the dataset names may be missing here or fail to build: that is not our bug
        rate, why = None, f"its env {spec_id!r} cannot be made here ({type(e).__name__}: {e})"
    else:
        why = f"its env {spec_id!r} has no render_fps"
    if not rate:
        raise DataError(f"cannot tell the dataset's control rate: {why}; pass --fps", file=file, key="env_spec")
    return int(round(float(rate))), f"render_fps of {spec_id}"


def _pointmaze_name(dataset) -> str | None:
    """The maze (umaze / medium / large) of a PointMaze dataset, from its env spec (kwargs or id)."""
    from ..envs.maze import MAZES

    spec = dataset.env_spec
    if spec is None:
        return None
    maze = (spec.kwargs or {}).get("maze")
    if maze in MAZES:
        return maze
    m = _POINTMAZE_ID.match(spec.id or "")
    return m.group(1).lower() if m else None


def _convert_dict_or_box(dataset, env: str, first, data_dir: Path, *, repo_id: str, root, fps: int | None,
                         overwrite: bool) -> DatasetSummary:
    """PointMaze and generic datasets (the module docstring)."""
    data_file, meta_file = data_dir / "main_data.hdf5", data_dir / "metadata.json"
    keys = observation_keys(dataset.observation_space, file=meta_file)
    action_shape = _box_shape(dataset.action_space, file=meta_file, key="action_space")
    state_dim, env_dim = _flat_dim(keys[OBS_STATE]), _flat_dim(keys[OBS_ENV_STATE])
    infos = first.infos or {}
    success_key = next((k for k in (SUCCESS_INFO, "is_success") if k in infos), None)
    spec_id = dataset.env_spec.id if dataset.env_spec is not None else None
    meta = {"source_format": "minari", "source_dir": str(data_dir.parent.resolve()), "dataset_id": dataset.id,
            "env_spec_id": spec_id, "minari_version": dataset.minari_version, "env": env,
            "observation_keys": keys, "action_shape": list(action_shape), "reward_convention": "as recorded",
            "done_rule": "True on the last frame of an episode that terminated (Minari terminations)",
            "success_from": f"infos/{success_key}" if success_key else None}
    if env == POINTMAZE:
        want = {OBS_STATE: [["observation", [4]]],
                OBS_ENV_STATE: [["achieved_goal", [2]], ["desired_goal", [2]]]}
        if keys != want or action_shape != (POINTMAZE_ACTION_DIM,):
            raise DataError(f"a PointMaze dataset must have gymnasium-robotics' spaces (observation (4,), "
                            f"achieved_goal (2,), desired_goal (2,); action ({POINTMAZE_ACTION_DIM},)), got "
                            f"observation keys {keys} and action {action_shape}; convert it with --env generic instead",
                            file=meta_file, key="observation_space")
        fps, fps_from = POINTMAZE_FPS, "PointMaze (MuJoCo timestep 0.01 s, frame_skip 1)"
        maze = _pointmaze_name(dataset)
        meta["maze"] = maze
        task = task_text(maze) if maze else "reach the goal of the maze"
    else:
        fps, fps_from = _generic_fps(dataset, fps, file=meta_file)
        task = dataset.id or spec_id or "minari dataset"
    meta["fps_from"] = fps_from
    layout = Layout(state_dim=state_dim, action_dim=int(np.prod(action_shape, dtype=int)),
                    environment_state_dim=env_dim or None, has_success=success_key is not None)
    reader = _DictOrBoxReader(keys, action_shape, data_file, task, success_key)
    return write_lerobot_dataset(
        _episodes(dataset, reader, data_file), repo_id=repo_id, root=root, fps=fps, layout=layout,
        overwrite=overwrite, robot_type="point" if env == POINTMAZE else None, gralp_meta=meta, source=data_file,
        total=dataset.total_episodes, desc=f"minari {env}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset_dir", help="local Minari dataset folder (<name>-vN holding data/) or its data/")
    parser.add_argument("--env", default=None, choices=ENVS,
                        help="override the env inferred from the dataset (generic: the Box / Dict-of-Box rule, "
                             "rewards as recorded)")
    parser.add_argument("--fps", type=int, default=None,
                        help="frame rate of a generic dataset (default: its env's render_fps, when it can be made)")
    parser.add_argument("--source-reward", default="auto", choices=REWARD_CONVENTIONS,
                        help="reward convention of the dataset's Adroit door/hammer/relocate rewards: gymnasium "
                             "(gymnasium-robotics >= 1.2.1's flipped -v1 reward) or d4rl; auto reads it where "
                             "certain (-v2 ids, or a pinned gymnasium-robotics release) and otherwise refuses")
    parser.add_argument("--kitchen-tasks", nargs="+", default=None, metavar="TASK",
                        help="the kitchen subtasks of the dataset, when its observation space and env spec do not "
                             "name them (e.g. microwave kettle 'light switch' 'slide cabinet')")


def run(args: argparse.Namespace) -> DatasetSummary:
    return convert(args.dataset_dir, repo_id=args.repo_id, root=args.root, env=args.env,
                   source_reward=args.source_reward, kitchen_tasks=args.kitchen_tasks, fps=args.fps,
                   overwrite=args.overwrite)
