"""In-memory training batches with exactly LeRobotDataset's delta windows, for experiments and benchmarks.

``lerobot-train`` reads batches through :class:`~lerobot.datasets.LeRobotDataset`, which costs about 10 ms
per sample on a 2-core CPU (it converts every frame of every window element by element). Parameter
sweeps (``scripts/sweep.py``) instead load the dataset's columns once and cut the same windows with tensor
indexing: the same clamping to the episode bounds and the same ``<key>_is_pad`` masks as LeRobot's
``DatasetReader._get_query_indices`` (``tests/test_windows.py`` checks equality with LeRobotDataset).
"""

from __future__ import annotations

import torch
from lerobot.datasets import LeRobotDataset


def whole_columns(dataset: LeRobotDataset, keys: list[str]) -> dict[str, torch.Tensor]:
    """The dataset's columns ``keys`` as tensors, each converted whole by one slice: 0.3 s for 100k frames,
    where iterating a column's rows into ``torch.stack`` takes about 110 s per column."""
    return dict(dataset.hf_dataset.with_format("torch", columns=list(keys))[:])


class InMemoryWindows:
    """Random batches of delta windows from a LeRobotDataset held in memory.

    Args:
        dataset: a LeRobotDataset (its non-video columns are loaded once).
        delta_indices: ``{key: [frame offsets]}``, e.g. from a policy config's ``*_delta_indices``.
        keys: extra keys returned for the sampled frame only (no window), e.g. ``episode_index``.
        episodes: if given, :meth:`sample` draws only frames of these episodes (a training split); windows
            are still cut from the whole dataset, as LeRobotDataset(episodes=...) cuts them within each episode.
    """

    def __init__(self, dataset: LeRobotDataset, delta_indices: dict[str, list[int]],
                 keys: tuple[str, ...] = ("episode_index", "index"), episodes: list[int] | None = None):
        needed = sorted(set(delta_indices) | set(keys) | {"episode_index"})
        missing = sorted(set(needed) - set(dataset.hf_dataset.column_names))
        if missing:
            raise KeyError(f"dataset {dataset.repo_id} has no column(s) {missing}")
        self.columns = whole_columns(dataset, needed)
        self.delta_indices = {k: torch.as_tensor(v, dtype=torch.long) for k, v in delta_indices.items()}
        self.keys = keys
        bounds = dataset.meta.episodes
        self.ep_start = torch.as_tensor(bounds["dataset_from_index"], dtype=torch.long)
        self.ep_end = torch.as_tensor(bounds["dataset_to_index"], dtype=torch.long)
        self.episode_of = self.columns["episode_index"].long().view(-1)
        self.num_frames = len(self.episode_of)
        if episodes is None:
            self.sample_frames = torch.arange(self.num_frames)
        else:
            self.sample_frames = torch.nonzero(torch.isin(self.episode_of, torch.as_tensor(episodes))).view(-1)
            if len(self.sample_frames) == 0:
                raise ValueError(f"dataset {dataset.repo_id} has no frame in episodes {list(episodes)[:10]}")

    def __len__(self) -> int:
        return self.num_frames

    def get(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The items at absolute frame indices ``idx`` (B,), stacked as a collated batch."""
        idx = torch.as_tensor(idx, dtype=torch.long)
        ep = self.episode_of[idx]
        start, end = self.ep_start[ep][:, None], self.ep_end[ep][:, None]
        batch: dict[str, torch.Tensor] = {}
        for key, deltas in self.delta_indices.items():
            query = idx[:, None] + deltas[None]
            batch[f"{key}_is_pad"] = (query < start) | (query >= end)
            batch[key] = self.columns[key][torch.minimum(torch.maximum(query, start), end - 1)]
        for key in self.keys:
            if key not in batch:
                batch[key] = self.columns[key][idx]
        return batch

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """A batch of windows at frames drawn uniformly (with replacement) from the sampled episodes."""
        pick = torch.randint(0, len(self.sample_frames), (batch_size,), generator=generator)
        return self.get(self.sample_frames[pick])


def policy_delta_indices(config, dataset: LeRobotDataset) -> dict[str, list[int]]:
    """The ``{key: offsets}`` LeRobot's ``resolve_delta_timestamps`` would build for ``config``, without the cameras:
    these windows are read from the dataset's columns, and camera frames (videos) are not columns. A policy that
    uses cameras (``config.image_keys``) is refused: train and evaluate it with lerobot-train and lerobot-eval."""
    out = {}
    for key, feature in dataset.meta.features.items():
        if key == "next.reward" and config.reward_delta_indices is not None:
            out[key] = list(config.reward_delta_indices)
        elif key == "action" and config.action_delta_indices is not None:
            out[key] = list(config.action_delta_indices)
        elif key.startswith("observation.") and config.observation_delta_indices is not None:
            if feature["dtype"] in ("video", "image"):
                if key in getattr(config, "image_keys", ()):
                    raise ValueError(
                        f"dataset {dataset.repo_id}: camera '{key}': the in-process tools (gralp-diagnose, "
                        "scripts/sweep.py, the figure scripts) read windows from the dataset's columns and do not "
                        "decode camera frames; train and evaluate a camera policy with lerobot-train and "
                        "lerobot-eval, or pass ignore_image_features=true"
                    )
                continue
            out[key] = list(config.observation_delta_indices)
    return out
