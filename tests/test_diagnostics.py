"""gralp-diagnose: Monte-Carlo returns by the target's rules, held-out episodes by LeRobot's split, the health
report's values against what they are defined as, and the console script on a saved checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO_ROOT, subprocess_env
from synthetic import write_synthetic_dataset

from lerobot_gralp import diagnostics
from lerobot_gralp.protocol import first_seed, split_episodes

BIN = Path(sys.executable).parent


def test_discounted_returns_follow_the_targets_episode_end_rules():
    rewards = torch.tensor([0.0, 0.0, 1.0, 1.0, 1.0, 1.0])
    episode = torch.tensor([0, 0, 0, 1, 1, 1])
    terminal = torch.tensor([True, False])
    g = diagnostics.discounted_returns(rewards, episode, terminal, discount=0.5)
    # terminal: every reward to the end; time-out: the last reward is left out, as the cut target leaves it out
    assert g.tolist() == pytest.approx([0.25, 0.5, 1.0, 1.5, 1.0, 0.0])


def test_split_episodes_is_lerobots_eval_split(tmp_path):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_train_eval_datasets
    from lerobot.policies.factory import make_policy_config

    import lerobot_policy_gralp  # noqa: F401

    root = tmp_path / "ds"
    write_synthetic_dataset(root, n_episodes=7)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/synthetic", root=str(root), eval_split=0.3),
                              policy=make_policy_config("gralp", device="cpu", push_to_hub=False))
    train_ds, eval_ds = make_train_eval_datasets(cfg)
    tasks = list(train_ds.meta.episodes["tasks"])
    assert split_episodes(tasks, 0.3) == (list(train_ds.episodes), list(eval_ds.episodes)) == ([0, 1, 2, 3], [4, 5, 6])
    # per task, in episode order; a subset restricts the split
    assert split_episodes([["a"], ["b"], ["a"], ["b"], ["a"]], 0.4) == ([0, 1], [2, 4, 3])
    assert split_episodes([["a"]] * 5, 0.2, episodes=[0, 2, 4]) == ([0, 2], [4])
    assert split_episodes([["a"]] * 3, 0.0) == ([0, 1, 2], [])
    with pytest.raises(ValueError, match="leaves no training episode"):
        split_episodes([["a"]], 0.5)
    assert (first_seed("validation"), first_seed("test")) == (100_000, 200_000)


def test_held_out_episodes_from_the_training_record():
    tasks = [["t"]] * 10
    record = {"repo_id": "local/a", "root": "/data/a", "episodes": None, "eval_split": 0.2}
    assert diagnostics.held_out_episodes(record, "local/a", "/data/a", tasks)[:2] == ([8, 9], True)
    eps, held, note = diagnostics.held_out_episodes(record, "local/b", "/data/b", tasks)
    assert (eps, held) == (list(range(10)), True) and "not on this dataset" in note
    eps, held, note = diagnostics.held_out_episodes(None, "local/a", "/data/a", tasks)
    assert (eps, held) == (list(range(10)), None) and "may include episodes it trained on" in note
    everything = {**record, "eval_split": 0.0}
    eps, held, note = diagnostics.held_out_episodes(everything, "local/a", "/data/a", tasks)
    assert (eps, held) == (list(range(10)), False) and "training episodes" in note
    subset = {**record, "episodes": [0, 1, 2, 3], "eval_split": 0.0}
    assert diagnostics.held_out_episodes(subset, "local/a", "/data/a", tasks)[:2] == (list(range(4, 10)), True)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny GRALP trained 4 steps on synthetic data, saved as lerobot-train saves it, with 2 of 8 episodes held
    out."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors
    from test_policy import small_config

    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    tmp = tmp_path_factory.mktemp("diag")
    root = tmp / "ds"
    write_synthetic_dataset(root, n_episodes=8)
    meta = LeRobotDatasetMetadata("local/synthetic", root=root)
    small = {k: getattr(small_config(), k) for k in ("horizon", "latent_dim", "encoder_hidden_dim", "prior_hidden_dim",
                                                      "decoder_hidden_dim", "film_embed_dim", "critic_hidden_dim",
                                                      "planner_layers", "planner_heads", "planner_dim",
                                                      "num_train_timesteps", "num_inference_steps", "cem_population")}
    torch.manual_seed(0)
    cfg = make_policy_config("gralp", device="cpu", push_to_hub=False, planner_context=2, stage1_steps=2,
                             stage2_steps=2, **small)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    dataset = LeRobotDataset("local/synthetic", root=root)
    windows = InMemoryWindows(dataset, policy_delta_indices(cfg, dataset), episodes=list(range(6)))
    opt = torch.optim.Adam(policy.get_optim_params())
    for _ in range(4):
        loss, _ = policy.forward(pre(windows.sample(16, torch.Generator().manual_seed(0))))
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
    policy.eval()
    out = tmp / "ckpt"
    for part in (policy, pre, post):
        part.save_pretrained(out)
    TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/synthetic", root=str(root), eval_split=0.25),
                        policy=cfg, output_dir=out)._save_pretrained(out)
    return {"ckpt": out, "root": root, "policy": policy, "pre": pre, "windows": windows}


def test_health_report_values_are_what_they_say(checkpoint):
    policy, pre, windows = checkpoint["policy"], checkpoint["pre"], checkpoint["windows"]
    returns, terminal = diagnostics.dataset_returns(policy, windows)
    frames = torch.nonzero(windows.episode_of >= 6).view(-1)
    report = diagnostics.health_report(policy, pre, windows, frames, returns, terminal, seed=0, batch_size=7)
    # recompute the value statistics directly, in one batch
    batch = pre(windows.get(frames))
    values = diagnostics.chunk_values(policy, batch, torch.Generator().manual_seed(0))
    fit = values["informative"]
    q, g = values["q_data"][fit], returns[frames][fit]
    assert report["n_chunks"] == int(fit.sum())
    timeouts = [ep for ep in (6, 7) if not bool(policy._episode_terminal[ep])]
    assert int((~fit).sum()) == len(timeouts)  # only a time-out's last frame carries no target
    assert report["q_data_mean"] == pytest.approx(float(q.mean()), abs=1e-5)
    assert report["q_data_max"] == pytest.approx(float(q.max()), abs=1e-5)
    assert report["mc_return_max"] == pytest.approx(float(g.max()))
    assert report["q_bias_mean"] == pytest.approx(report["q_data_mean"] - report["mc_return_mean"], abs=1e-5)
    from scipy.stats import spearmanr

    assert report["q_mc_spearman"] == pytest.approx(spearmanr(q.numpy(), g.numpy()).statistic, abs=1e-4)
    # the decoder errors are per valid step; a shuffled latent is another chunk's
    assert report["decode_mse_posterior"] > 0 and report["decode_mse_shuffled"] > 0
    assert report["action_variance"] == pytest.approx(
        float(batch["action"][~batch["action_is_pad"]].var(dim=0).mean()), rel=1e-4)
    # the off-support samples are the planner's Gaussian at twice its std
    w = policy._window(batch)
    z = policy.encode_window(w)
    plan = policy.plan_over_window(w, z)
    assert (values["q_planner_mean"] - policy.critic.q_min(w.boundary[:, -2], plan.mean[:, -1])).abs().max() < 1e-5


def test_gralp_diagnose_console_script(checkpoint):
    cmd = [str(BIN / "gralp-diagnose"), str(checkpoint["ckpt"]), "--repo-id", "local/synthetic",
           "--root", str(checkpoint["root"])]
    proc = subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    report = json.loads(lines[-1])
    assert report["episodes"] == [6, 7] and report["held_out"] is True
    for key in ("q_data_mean", "q_data_max", "mc_return_mean", "mc_return_max", "q_bias_mean", "q_mc_spearman",
                "q_offsupport_minus_data", "decode_mse_posterior", "decode_mse_shuffled", "action_variance"):
        assert key in report
    assert any(line.startswith("calibration") for line in lines)
    bad = subprocess.run([str(BIN / "gralp-diagnose"), str(checkpoint["root"]), "--repo-id", "local/synthetic",
                          "--root", str(checkpoint["root"])], env=subprocess_env(), capture_output=True, text=True,
                         timeout=300, cwd=REPO_ROOT)
    assert bad.returncode == 2 and "no config.json" in bad.stderr
