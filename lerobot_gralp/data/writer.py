"""Atomic, validated writing of LeRobotDataset v3 folders: the one writer every converter and collector uses.

Episodes are validated before anything touches the disk at ``root``: every frame array must have the
layout's shape, be finite, and every episode must be non-empty with equal lengths across keys. The
dataset is written by LeRobot's own :class:`~lerobot.datasets.LeRobotDataset` writer into a temporary
folder beside ``root`` (``.<name>.partial-<pid>``) and renamed onto ``root`` only after ``finalize()``:
a failure or a kill leaves no partial dataset at ``root``. A temp folder left by a killed writer is
removed by the next write to the same ``root``. An existing ``root`` is refused unless ``overwrite=True``.
"""

from __future__ import annotations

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


def _remove_stale_partials(root: Path) -> None:
    """Delete temp folders of earlier writes to ``root`` whose process is gone (e.g. killed mid-write)."""
    for path in root.parent.glob(f".{root.name}.partial-*"):
        pid = path.name.rsplit("-", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except PermissionError:  # alive, owned by someone else
            continue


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
    from lerobot.datasets import LeRobotDataset

    root = Path(root).resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"target '{root}' already exists; pass --overwrite to replace it")
    root.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(root)
    tmp = _partial_dir(root)
    if tmp.exists():
        shutil.rmtree(tmp)
    features = layout.features()
    start = time.perf_counter()
    n_eps = n_frames = 0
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
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    except BaseException:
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
