"""Pre/post-processing pipelines for GRALP, built from LeRobot's own processor steps.

Input: rename -> add batch dim -> device -> normalise (states MEAN_STD, actions MIN_MAX with the
dataset statistics). Output: unnormalise actions -> cpu. This is LeRobot's default pipeline pair, as
TD-MPC uses it; GRALP needs nothing beyond it because rewards, padding masks and ``episode_index`` pass
through the pipeline unchanged. The one addition is ``state_std_floor``: the state statistics' std is
floored before the pipeline is built, so the normalizer step (and the checkpoint's saved statistics) carry it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from lerobot.configs.types import NormalizationMode
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_gralp import GralpConfig


def floor_state_std(
    config: GralpConfig, dataset_stats: dict[str, dict[str, Any]] | None
) -> dict[str, dict[str, Any]] | None:
    """``dataset_stats`` with ``std`` at least ``config.state_std_floor`` for every standardized state key
    (``observation.state``, ``observation.environment_state``), as a new dict; other keys and stats are unchanged,
    and without a floor (or stats) the input itself is returned."""
    if dataset_stats is None or config.state_std_floor <= 0.0:
        return dataset_stats
    stats = dict(dataset_stats)
    for key in config.state_keys:
        mode = config.normalization_mapping.get(config.input_features[key].type.value)
        if mode != NormalizationMode.MEAN_STD or key not in stats or "std" not in stats[key]:  # modes may be str
            continue
        std = stats[key]["std"]
        floored = (torch.clamp(std, min=config.state_std_floor) if isinstance(std, torch.Tensor)
                   else np.maximum(np.asarray(std), config.state_std_floor))
        stats[key] = {**stats[key], "std": floored}
    return stats


def make_gralp_pre_post_processors(
    config: GralpConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, floor_state_std(config, dataset_stats))
