"""``GralpConfig.reward_from``: stage 2 on datasets without a reward, the reward derived from success flags or
episode ends. Hand-worked windows, per-episode tables read from a real LeRobotDataset, and bit-for-bit
equality with training on a dataset that stores the same reward."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from synthetic import ACTION_DIM, ENV_DIM, STATE_DIM, optimize, synthetic_episodes

from lerobot_gralp.configuration_gralp import GralpConfig
from lerobot_gralp.data.layout import Layout
from lerobot_gralp.data.writer import Episode, reward_done_success, write_lerobot_dataset
from lerobot_gralp.modeling_gralp import GralpPolicy
from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices


def config(**overrides) -> GralpConfig:
    kwargs = dict(
        device="cpu",
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
                        "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        horizon=4, latent_dim=4, encoder_hidden_dim=32, prior_hidden_dim=32, decoder_hidden_dim=64,
        film_embed_dim=32, critic_hidden_dim=32, planner_layers=2, planner_heads=2, planner_dim=32,
        planner_context=2, num_train_timesteps=20, num_inference_steps=4, cem_population=16,
        stage1_steps=1, stage2_steps=4,
    )
    kwargs.update(overrides)
    return GralpConfig(**kwargs)


def test_derived_reward_windows_by_hand():
    """planner_context 1, H 4: offsets 0..3. Episode 0 = frames 0-9, successful; episode 1 = frames 10-14, not.
    Frame 8 of episode 0: queries 8, 9, 10, 11 -> padded from 10 on, clamped to 9 (its last frame, reward 1);
    frame 12 of episode 1: queries 12-15 -> 15 padded; no reward (a failed episode)."""
    policy = GralpPolicy(config(planner_context=1))
    assert policy.config.reward_offsets == [0, 1, 2, 3]
    policy.config.reward_from = "success"
    policy._episode_bounds = (torch.tensor([0, 10]), torch.tensor([9, 14]), torch.tensor([True, False]))
    rewards, is_pad = policy.derived_reward_windows({"index": torch.tensor([8, 12]),
                                                     "episode_index": torch.tensor([0, 1])})
    assert rewards.tolist() == [[0, 1, 1, 1], [0, 0, 0, 0]]
    assert is_pad.tolist() == [[False, False, True, True], [False, False, False, True]]
    with pytest.raises(KeyError, match="'index'"):
        policy.derived_reward_windows({"episode_index": torch.tensor([0])})


def _tiny_dataset(root: Path, *, with_reward: bool, with_success: bool = True):
    """3 episodes of 5 frames: a success on frame 2 of episode 0, none in episode 1, on the last of episode 2."""
    episodes = []
    for success_at in (2, None, 4):
        success = np.zeros(5, bool)
        if success_at is not None:
            success[success_at] = True
        frames = {"observation.state": np.zeros((5, STATE_DIM), np.float32),
                  "action": np.zeros((5, ACTION_DIM), np.float32),
                  **reward_done_success(success.astype(np.float32), terminal_at_end=False,
                                        success=success if with_success else None)}
        if not with_reward:
            del frames["next.reward"]
        episodes.append(Episode(frames, "t"))
    layout = Layout(state_dim=STATE_DIM, action_dim=ACTION_DIM, has_success=with_success)
    features = layout.features()
    if not with_reward:
        del features["next.reward"]
    write_lerobot_dataset(episodes, repo_id="local/r", root=root, fps=10,
                          layout=SimpleNamespace(features=lambda: features, cameras=()))
    from lerobot.datasets import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/r", root=root)


def test_episode_tables_from_a_dataset_without_reward(tmp_path):
    meta = _tiny_dataset(tmp_path / "r", with_reward=False)
    state_only = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
    with pytest.raises(ValueError, match="--policy.reward_from=success"):  # the refusal points to the option
        GralpPolicy(config(input_features=state_only), dataset_meta=meta)
    policy = GralpPolicy(config(input_features=state_only, reward_from="success"), dataset_meta=meta)
    first, last, success = policy._episode_bounds
    assert (first.tolist(), last.tolist(), success.tolist()) == ([0, 5, 10], [4, 9, 14], [True, False, True])
    assert policy._episode_terminal.tolist() == [True, False, True]  # terminal where the reward is 1
    policy = GralpPolicy(config(input_features=state_only, reward_from="episode_end"), dataset_meta=meta)
    assert policy._episode_bounds[2].tolist() == [True, True, True]
    assert policy.config.reward_delta_indices is None  # no reward window is loaded
    with pytest.raises(ValueError, match="episode_end must be 'auto' with reward_from='success'"):
        config(reward_from="success", episode_end="terminal")
    meta = _tiny_dataset(tmp_path / "s", with_reward=False, with_success=False)
    with pytest.raises(ValueError, match="needs a 'next.success' feature.*reward_from=episode_end"):
        GralpPolicy(config(input_features=state_only, reward_from="success"), dataset_meta=meta)


def _train(cfg: GralpConfig, root: Path, steps: int = 5) -> list[dict]:
    from lerobot.datasets import LeRobotDataset

    dataset = LeRobotDataset("local/syn", root=root)
    torch.manual_seed(0)
    policy = GralpPolicy(cfg, dataset_meta=dataset.meta)
    windows = InMemoryWindows(dataset, policy_delta_indices(cfg, dataset))
    g = torch.Generator().manual_seed(1)
    return optimize(policy, (windows.sample(16, generator=g) for _ in range(steps)))


@pytest.mark.parametrize("mode", ["success", "episode_end"])
def test_derived_reward_trains_exactly_like_the_same_reward_stored(tmp_path, mode):
    """reward_from=success|episode_end on data without that reward gives, bit for bit, the losses of
    reward_from=dataset on the same data with the derived reward and terminals stored in it."""
    episodes = synthetic_episodes(10, seed=3, max_len=12)
    assert {bool(e.frames["next.success"].any()) for e in episodes} == {True, False}  # both kinds occur
    stored = []
    for e in episodes:
        frames = dict(e.frames)
        ok = mode == "episode_end" or bool(frames["next.success"].any())
        rewards = np.zeros(len(e), np.float32)
        rewards[-1] = float(ok)
        frames.update(reward_done_success(rewards, terminal_at_end=ok, success=frames["next.success"]))
        stored.append(dataclasses.replace(e, frames=frames))
    raw = [dataclasses.replace(e, frames={**e.frames, "next.reward": np.full((len(e), 1), 7.0, np.float32)})
           for e in episodes]  # a reward that must be ignored
    layout = Layout(state_dim=STATE_DIM, action_dim=ACTION_DIM, environment_state_dim=ENV_DIM)
    for name, eps in (("stored", stored), ("raw", raw)):
        write_lerobot_dataset(eps, repo_id="local/syn", root=tmp_path / name, fps=10, layout=layout)
    reference = _train(config(episode_end="auto"), tmp_path / "stored")
    derived = _train(config(reward_from=mode), tmp_path / "raw")
    stage2 = [i for i in reference if "td_loss" in i]
    assert len(stage2) >= 3
    assert [i for i in derived if "td_loss" in i] == stage2
    ignored = _train(config(episode_end="auto"), tmp_path / "raw")  # the stored 7s do change the losses
    assert [i for i in ignored if "td_loss" in i] != stage2
