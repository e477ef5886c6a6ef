"""The in-memory window sampler used by the sweep scripts equals LeRobotDataset's own windows."""

import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from synthetic import write_synthetic_dataset
from test_policy import small_config

from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices


def test_in_memory_windows_equal_lerobot_dataset(tmp_path):
    root = tmp_path / "ds"
    write_synthetic_dataset(root, n_episodes=5)
    cfg = small_config(input_features={}, output_features={})
    from lerobot.datasets import LeRobotDatasetMetadata

    dt = resolve_delta_timestamps(cfg, LeRobotDatasetMetadata("local/synthetic", root=root))
    ds = LeRobotDataset("local/synthetic", root=root, delta_timestamps=dt)
    windows = InMemoryWindows(ds, policy_delta_indices(cfg, ds))
    idx = torch.tensor([0, 1, 5, len(ds) // 2, len(ds) - 2, len(ds) - 1])
    fast = windows.get(idx)
    slow = torch.utils.data.default_collate([ds[int(i)] for i in idx])
    assert set(policy_delta_indices(cfg, ds)) == set(dt)
    for key in list(dt) + [f"{k}_is_pad" for k in dt] + ["episode_index", "index"]:
        torch.testing.assert_close(fast[key], slow[key].to(fast[key].dtype), msg=key, rtol=0, atol=0)
