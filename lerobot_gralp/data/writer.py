"""Atomic, validated writing of LeRobotDataset v3 folders: the one writer every converter and collector uses.

Episodes are validated before anything touches the disk at ``root``: every frame array must have the
layout's shape, be finite, and every episode must be non-empty with equal lengths across keys. The
dataset is written by LeRobot's own :class:`~lerobot.datasets.LeRobotDataset` writer into a temporary
folder beside ``root`` (``.<name>.partial-<pid>``) and moved onto ``root`` only after ``finalize()``:
a failure or a kill leaves no partial dataset at ``root``.

``--overwrite`` swaps rather than deletes: the old dataset is renamed aside (``.<name>.old-<pid>``), the
new one renamed in, and only then the old one deleted, so at every instant one complete dataset exists
on disk (between the two renames it is the copy aside). Each write holds an exclusive lock on
``.<name>.lock`` beside ``root`` (:func:`target_lock`) from its first check to its last rename, so a second
write to the same ``root`` is refused while one runs, and the next write after a writer was killed knows
that what it finds was left by the dead one and finishes its work: the temp folder is removed, an old copy
aside is deleted when a dataset is at ``root`` (the swap completed) and moved back onto ``root`` when none is
(the swap was cut between its two renames). An existing ``root`` is refused unless ``overwrite=True``, and
even then only when it is a LeRobotDataset folder (``meta/info.json``) or an empty folder: a plain file, a
link or another folder is never deleted. This is checked before the write and again before the final rename
(something may have appeared at ``root`` meanwhile).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .layout import DONE, REWARD, SUCCESS, Layout

#: Extra, GRALP-specific metadata (e.g. D4RL reference scores) lives beside LeRobot's own meta files:
#: LeRobot ignores unknown keys in ``meta/info.json``, so they go to their own file.
GRALP_META_FILE = "meta/gralp.json"


class DataError(ValueError):
    """Bad input data. The message names the file, the key and the episode where it applies."""

    def __init__(self, message: str, *, file: str | os.PathLike | None = None, key: str | None = None,
                 episode: int | str | None = None):
        where = []
        if file is not None:
            where.append(f"file '{file}'")
        if key is not None:
            where.append(f"key '{key}'")
        if episode is not None:
            where.append(f"episode {episode}")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)
        self.file, self.key, self.episode = file, key, episode


class TargetExistsError(DataError, FileExistsError):
    """The output ``--root`` exists and may not be replaced (no ``--overwrite``, or not a dataset)."""


@dataclass
class Episode:
    """One episode as whole arrays: ``frames[key]`` has shape (T, *feature_shape)."""

    frames: dict[str, np.ndarray]
    task: str
    #: where it came from, for error messages (e.g. "demo_3" or an integer index)
    source_id: int | str | None = None

    def __len__(self) -> int:
        return len(next(iter(self.frames.values()))) if self.frames else 0


@dataclass
class DatasetSummary:
    repo_id: str
    root: Path
    episodes: int
    frames: int
    fps: int
    features: list[str]
    seconds: float
    extra: dict = field(default_factory=dict)

    def line(self) -> str:
        feats = ", ".join(self.features)
        return (
            f"wrote {self.episodes} episodes, {self.frames} frames at {self.fps} fps to {self.root} "
            f"(repo_id {self.repo_id}; features: {feats}) in {self.seconds:.1f}s"
        )


def validate_episode(ep: Episode, layout_features: Mapping[str, dict], *, file=None) -> None:
    """Raise :class:`DataError` unless ``ep`` matches the feature spec exactly."""
    epid = ep.source_id
    expected = set(layout_features)
    missing = sorted(expected - set(ep.frames))
    if missing:
        raise DataError(f"missing features {missing}", file=file, key=missing[0], episode=epid)
    extra = sorted(set(ep.frames) - expected)
    if extra:
        raise DataError(f"unexpected features {extra} (not in the layout)", file=file, key=extra[0], episode=epid)
    lengths = {k: len(v) for k, v in ep.frames.items()}
    if not lengths or max(lengths.values()) == 0:
        raise DataError("episode is empty (0 frames)", file=file, episode=epid)
    if len(set(lengths.values())) > 1:
        raise DataError(f"ragged episode: per-key lengths {lengths}", file=file, episode=epid)
    for key, ft in layout_features.items():
        arr = np.asarray(ep.frames[key])
        want = tuple(ft["shape"])
        if arr.shape[1:] != want:
            raise DataError(
                f"expected per-frame shape {want}, got {arr.shape[1:]} (array shape {arr.shape})",
                file=file, key=key, episode=epid,
            )
        if ft["dtype"] == "float32" and not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)).ravel()
            raise DataError(
                f"non-finite values (NaN/inf) at frames {bad[:5].tolist()}", file=file, key=key, episode=epid
            )


def _partial_dir(root: Path) -> Path:
    return root.parent / f".{root.name}.partial-{os.getpid()}"


def _old_dir(root: Path) -> Path:
    return root.parent / f".{root.name}.old-{os.getpid()}"


def _target(root: str | os.PathLike) -> Path:
    """``root`` made absolute without following a link at its end (a link is checked, not written through)."""
    return Path(os.path.abspath(os.fspath(root)))


@contextlib.contextmanager
def target_lock(root: Path, what: str = "a dataset"):
    """Hold an exclusive ``flock`` on ``.<name>.lock`` beside ``root`` for a whole write.

    Every writer to ``root`` holds it from its first check to its last rename, so whoever gets it knows that
    any temp folder or old copy of ``root`` it finds was left by a writer that died. Another process holding
    it is a :class:`TargetExistsError` (two writes to one folder at once; ``what`` names what is written in
    its message). The lock file stays (empty).
    """
    import fcntl

    root.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(root.parent / f".{root.name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise TargetExistsError(f"another process is writing {what} to '{root}' (it holds "
                                    f".{root.name}.lock); wait for it to finish") from None
        yield
    finally:
        os.close(fd)  # releases the lock


def recover_interrupted_writes(root: str | os.PathLike) -> None:
    """Finish what writers to ``root`` killed midway left behind (see the module docstring). Call it while
    holding :func:`target_lock`: every ``.<name>.partial-*`` / ``.<name>.old-*`` is then a dead writer's."""
    root = _target(root)
    if not root.parent.is_dir():
        return
    for old in sorted(root.parent.glob(f".{root.name}.old-*")):
        if root.exists() or root.is_symlink():
            shutil.rmtree(old, ignore_errors=True)  # the swap completed; the old copy was not yet deleted
        else:
            os.replace(old, root)  # killed between the two renames: put the old dataset back
    for path in root.parent.glob(f".{root.name}.partial-*"):
        shutil.rmtree(path, ignore_errors=True)


def _check_parents(root: Path) -> None:
    for parent in root.parents:
        if parent.exists():
            if not parent.is_dir():
                raise TargetExistsError(f"'{parent}' is a file, so no dataset folder can be made below it",
                                        file=root)
            return


def _check_replaceable(root: Path, overwrite: bool) -> None:
    """Raise :class:`TargetExistsError` unless nothing is at ``root`` or ``overwrite`` may replace what is."""
    if not root.exists() and not root.is_symlink():
        return
    if not overwrite:
        raise TargetExistsError(f"target '{root}' already exists; pass --overwrite to replace it")
    if root.is_symlink() or not root.is_dir():
        raise TargetExistsError(f"target '{root}' exists and is not a dataset folder (a file or a link); "
                                "--overwrite replaces only a LeRobotDataset folder: remove it or choose another --root")
    if not (root / "meta" / "info.json").is_file() and any(root.iterdir()):
        raise TargetExistsError(f"target '{root}' is a non-empty folder without meta/info.json, not a LeRobotDataset; "
                                "--overwrite replaces only a dataset: remove it or choose another --root")


def check_target(root: str | os.PathLike, overwrite: bool) -> Path:
    """The absolute ``root`` if a dataset may be written there, else a :class:`TargetExistsError`.

    Call it before any slow work (a converter checks before it reads its input); the writer checks again,
    under the lock, before it starts and before its final rename. Interrupted writes to ``root`` are
    recovered first, so a dataset restored from an interrupted swap counts as existing.
    """
    with _locked_target(root, overwrite) as root:
        return root


@contextlib.contextmanager
def _locked_target(root: str | os.PathLike, overwrite: bool):
    """The absolute ``root``, checked as :func:`check_target` does, with :func:`target_lock` held while in use."""
    root = _target(root)
    _check_parents(root)
    with target_lock(root):
        recover_interrupted_writes(root)
        _check_replaceable(root, overwrite)
        yield root


def _swap_into_place(tmp: Path, root: Path, overwrite: bool) -> None:
    """Move the finished dataset ``tmp`` onto ``root`` (under the lock). What is at ``root`` now is checked again
    (it may have appeared during the write); an existing dataset is renamed aside first and deleted last, so
    a kill at any point leaves one whole dataset on disk (see :func:`recover_interrupted_writes`)."""
    _check_replaceable(root, overwrite)
    replace_folder(tmp, root)


def replace_folder(tmp: Path, root: Path) -> None:
    """Rename the finished folder ``tmp`` onto ``root``; a folder already at ``root`` is renamed aside first
    (``.<name>.old-<pid>``) and deleted last, so a kill at any point leaves one whole copy on disk, which
    :func:`recover_interrupted_writes` puts back or cleans up. Call it holding :func:`target_lock`. A link at
    ``root`` is refused (:class:`TargetExistsError`): replacing it would leave its target as it was."""
    if root.is_symlink():
        raise TargetExistsError(f"'{root}' is a symbolic link; a folder is written only where none is or a real "
                                "folder is: pass the link's target instead")
    if not root.exists():
        os.replace(tmp, root)
        return
    old = _old_dir(root)
    if old.exists():
        shutil.rmtree(old)
    os.replace(root, old)
    try:
        os.replace(tmp, root)
    except BaseException:
        os.replace(old, root)
        raise
    shutil.rmtree(old, ignore_errors=True)


def write_lerobot_dataset(
    episodes: Iterable[Episode],
    *,
    repo_id: str,
    root: str | os.PathLike,
    fps: int,
    layout: Layout,
    overwrite: bool = False,
    robot_type: str | None = None,
    gralp_meta: Mapping | None = None,
    source: str | os.PathLike | None = None,
    total: int | None = None,
    desc: str = "episodes",
) -> DatasetSummary:
    """Validate and write ``episodes`` as a LeRobotDataset at ``root`` atomically.

    Args:
        episodes: iterable of :class:`Episode` (consumed lazily, one at a time).
        layout: the suite layout from :mod:`lerobot_gralp.data.layout`; it fixes the feature spec.
        gralp_meta: optional JSON-serializable metadata written to ``meta/gralp.json``.
        source: the input file, used in error messages.
        total: number of episodes, for the progress bar.
    """
    with _locked_target(root, overwrite) as root:
        return _write_locked(episodes, repo_id=repo_id, root=root, fps=fps, layout=layout, overwrite=overwrite,
                             robot_type=robot_type, gralp_meta=gralp_meta, source=source, total=total, desc=desc)


def _write_locked(episodes, *, repo_id, root: Path, fps, layout: Layout, overwrite, robot_type, gralp_meta, source,
                  total, desc) -> DatasetSummary:
    """The write itself, with ``root`` checked and locked by the caller."""
    from lerobot.datasets import LeRobotDataset

    tmp = _partial_dir(root)
    features = layout.features()
    start = time.perf_counter()
    n_eps = n_frames = 0
    ds = None
    try:
        ds = LeRobotDataset.create(
            repo_id=repo_id,
            fps=fps,
            features=features,
            root=tmp,
            robot_type=robot_type,
            use_videos=bool(layout.cameras),
        )
        for ep in tqdm(episodes, total=total, desc=desc, unit="ep"):
            validate_episode(ep, features, file=source)
            T = len(ep)
            for t in range(T):
                frame = {key: _frame_value(ep.frames[key][t], features[key]) for key in features}
                frame["task"] = ep.task
                ds.add_frame(frame)
            ds.save_episode()
            n_eps += 1
            n_frames += T
        if n_eps == 0:
            raise DataError("no episodes to write", file=source)
        ds.finalize()
        if gralp_meta is not None:
            (tmp / GRALP_META_FILE).write_text(json.dumps(dict(gralp_meta), indent=2, sort_keys=True))
        _swap_into_place(tmp, root, overwrite)
    except BaseException:
        if ds is not None:  # close LeRobot's writers first: their __del__ would flush buffers into tmp again
            with contextlib.suppress(Exception):
                ds.finalize()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return DatasetSummary(
        repo_id=repo_id,
        root=root,
        episodes=n_eps,
        frames=n_frames,
        fps=fps,
        features=list(features),
        seconds=time.perf_counter() - start,
    )


def _frame_value(value, ft: dict):
    if ft["dtype"] in ("video", "image"):
        return np.asarray(value, dtype=np.uint8)
    if ft["dtype"] == "bool":
        return np.asarray(value, dtype=bool).reshape(ft["shape"])
    return np.asarray(value, dtype=np.float32).reshape(ft["shape"])


def read_gralp_meta(root: str | os.PathLike) -> dict:
    """The ``meta/gralp.json`` of a dataset written here ({} when there is none)."""
    path = Path(root) / GRALP_META_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def reward_done_success(
    rewards: np.ndarray, terminal_at_end: bool, success: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The ``next.reward`` / ``next.done`` (/ ``next.success``) arrays of one episode of length T.

    ``next.done`` is True only on the last frame, and only when the episode ended in a terminal state
    (a time-out is not a terminal: a critic must still bootstrap through it).
    """
    rewards = np.asarray(rewards, dtype=np.float32).reshape(-1, 1)
    done = np.zeros((len(rewards), 1), dtype=bool)
    if terminal_at_end and len(done):
        done[-1] = True
    out = {REWARD: rewards, DONE: done}
    if success is not None:
        out[SUCCESS] = np.asarray(success, dtype=bool).reshape(-1, 1)
    return out
