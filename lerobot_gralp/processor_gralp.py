"""Pre/post-processing pipelines for GRALP, built from LeRobot's own processor steps.

Input: rename -> add batch dim -> device -> normalise (states MEAN_STD, actions MIN_MAX with the
dataset statistics). Output: unnormalise actions -> cpu. This is LeRobot's default pipeline pair, as
TD-MPC uses it; GRALP needs nothing beyond it because rewards, padding masks and ``episode_index`` pass
through the pipeline unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_gralp import GralpConfig


def make_gralp_pre_post_processors(
    config: GralpConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats)
