"""The normalization pipelines: LeRobot's default pair, with the state statistics' std floored
(``state_std_floor``). Values worked out by hand on two- and one-dimensional features."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import batch_to_transition, transition_to_batch

from lerobot_gralp.configuration_gralp import GralpConfig
from lerobot_gralp.processor_gralp import floor_state_std, make_gralp_pre_post_processors


def config(**overrides) -> GralpConfig:
    return GralpConfig(
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (1,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))},
        **overrides,
    )


# state: dim 0 nearly constant (std 1e-4), dim 1 wide (std 0.5); env: std 0.002; the action's std is tiny too.
STATS = {
    "observation.state": {"mean": np.array([0.5, 1.0]), "std": np.array([1e-4, 0.5]),
                          "min": np.array([0.4, 0.0]), "max": np.array([0.6, 2.0])},
    "observation.environment_state": {"mean": np.array([0.0]), "std": np.array([0.002]),
                                      "min": np.array([-0.01]), "max": np.array([0.01])},
    "action": {"mean": np.array([0.0]), "std": np.array([1e-4]), "min": np.array([-1.0]), "max": np.array([1.0])},
}


def test_floor_raises_only_the_small_state_stds():
    out = floor_state_std(config(state_std_floor=0.01), STATS)
    np.testing.assert_allclose(out["observation.state"]["std"], [0.01, 0.5])
    np.testing.assert_allclose(out["observation.environment_state"]["std"], [0.01])
    np.testing.assert_allclose(out["observation.state"]["mean"], [0.5, 1.0])
    np.testing.assert_allclose(out["action"]["std"], [1e-4])  # not a state key: untouched
    np.testing.assert_allclose(STATS["observation.state"]["std"], [1e-4, 0.5])  # the input is not modified
    torch.testing.assert_close(
        floor_state_std(config(state_std_floor=0.01), {"observation.state": {"std": torch.tensor([1e-4, 0.5])}})[
            "observation.state"]["std"], torch.tensor([0.01, 0.5]))


def test_no_floor_and_identity_states_leave_the_stats_alone():
    assert floor_state_std(config(state_std_floor=0.0), STATS) is STATS
    identity = {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.IDENTITY,
                "ENV": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MIN_MAX}
    out = floor_state_std(config(state_std_floor=0.01, normalization_mapping=identity), STATS)
    np.testing.assert_allclose(out["observation.state"]["std"], [1e-4, 0.5])
    np.testing.assert_allclose(out["observation.environment_state"]["std"], [0.01])


def test_default_floor_is_the_one_chosen_on_validation():
    assert config().state_std_floor == 0.01


def test_modes_given_as_strings_and_stats_as_lists_are_floored_too():
    # LeRobot's normalizer accepts mode names; a config read from JSON by hand may carry them
    mapping = {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ENV": "IDENTITY", "ACTION": "MIN_MAX"}
    cfg = config(state_std_floor=0.01)
    cfg.normalization_mapping = mapping
    out = floor_state_std(cfg, {"observation.state": {"std": [1e-4, 0.5]},
                                "observation.environment_state": {"std": [0.002]}})
    np.testing.assert_allclose(out["observation.state"]["std"], [0.01, 0.5])
    assert out["observation.environment_state"]["std"] == [0.002]


def test_negative_floor_is_refused():
    with pytest.raises(ValueError, match="GralpConfig.state_std_floor must be >= 0"):
        config(state_std_floor=-0.1)


def normalized(pre, state, env) -> tuple[list[float], list[float]]:
    out = pre({"observation.state": torch.tensor([state]), "observation.environment_state": torch.tensor([env]),
               "action": torch.zeros(1, 1)})
    return out["observation.state"][0].tolist(), out["observation.environment_state"][0].tolist()


def test_pipeline_standardizes_with_the_floored_std_and_the_checkpoint_keeps_it(tmp_path):
    # a drift of 0.02 off the mean on the near-constant dim: (0.52 - 0.5) / 1e-4 = 200 without the floor,
    # / 0.01 = 2 with it; the wide dim (2.0 - 1.0) / 0.5 = 2 either way; env 0.004 / 0.002 = 2 vs / 0.01 = 0.4.
    plain, _ = make_gralp_pre_post_processors(config(state_std_floor=0.0), STATS)
    state, env = normalized(plain, [0.52, 2.0], [0.004])
    np.testing.assert_allclose(state, [200.0, 2.0], rtol=1e-3)
    np.testing.assert_allclose(env, [2.0], rtol=1e-3)
    floored, _ = make_gralp_pre_post_processors(config(state_std_floor=0.01), STATS)
    state, env = normalized(floored, [0.52, 2.0], [0.004])
    np.testing.assert_allclose(state, [2.0, 2.0], rtol=1e-3)
    np.testing.assert_allclose(env, [0.4], rtol=1e-3)

    floored.save_pretrained(tmp_path)  # what lerobot-eval loads: the floored statistics, no config needed
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json",
                                                     to_transition=batch_to_transition, to_output=transition_to_batch)
    state, env = normalized(loaded, [0.52, 2.0], [0.004])
    np.testing.assert_allclose(state, [2.0, 2.0], rtol=1e-3)
    np.testing.assert_allclose(env, [0.4], rtol=1e-3)


def test_lerobot_factory_dispatches_to_the_floored_pipeline():
    # lerobot-train builds the processors through this factory (by the policy type's naming convention)
    from lerobot.policies.factory import make_pre_post_processors

    pre, _ = make_pre_post_processors(config(state_std_floor=0.01), dataset_stats=STATS)
    state, env = normalized(pre, [0.52, 2.0], [0.004])
    np.testing.assert_allclose(state, [2.0, 2.0], rtol=1e-3)
    np.testing.assert_allclose(env, [0.4], rtol=1e-3)
