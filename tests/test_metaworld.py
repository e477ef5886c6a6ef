"""``gralp-collect metaworld``: the frames are those of LeRobot's own MetaWorld env (what ``lerobot-eval
--env.type=metaworld`` feeds a policy), resized by the function the policy resizes the env's frames with; bad
arguments exit 2; and a camera checkpoint trained on the data runs in ``lerobot-eval --env.type=metaworld``."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import REPO_ROOT, subprocess_env

pytest.importorskip("metaworld", reason="pip install 'lerobot-policy-gralp[metaworld]'")

from lerobot_gralp.data.layout import ACTION, OBS_IMAGE, OBS_STATE  # noqa: E402
from lerobot_gralp.data.metaworld import make_env, run_episode, to_stored_frame  # noqa: E402
from lerobot_gralp.vision import resize  # noqa: E402

BIN = sys.executable.rsplit("/", 1)[0]


@pytest.fixture(scope="module")
def env():
    env = make_env("reach-v3")
    yield env
    env.close()


def test_stored_frames_are_the_policys_resize_of_the_env_frames():
    frame = np.random.default_rng(0).integers(0, 256, (48, 48, 3), dtype=np.uint8)
    stored = to_stored_frame(frame, 24)
    assert stored.shape == (24, 24, 3) and stored.dtype == np.uint8
    policy_view = resize(torch.from_numpy(frame).permute(2, 0, 1)[None].float() / 255, (24, 24))[0].permute(1, 2, 0)
    assert np.abs(stored / 255 - policy_view.numpy()).max() <= 0.5 / 255 + 1e-6  # uint8 rounding only
    assert to_stored_frame(frame, 48) is frame


def test_collector_records_lerobot_envs_observations_and_the_noisy_expert(env):
    frames, success = run_episode(env, seed=3, noise=0.5, horizon=3, image_size=32)
    assert not success and {k: v.shape for k, v in frames.items()} == {
        OBS_IMAGE: (3, 32, 32, 3), OBS_STATE: (3, 4), ACTION: (3, 4), "next.reward": (3, 1), "next.done": (3, 1),
        "next.success": (3, 1)}
    assert not frames["next.done"].any()  # a time-out, not a terminal
    # replay by hand: the expert on the full observation (whose first 4 entries are agent_pos), noise from seed 3
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for t in range(3):
        full = env._env.last
        np.testing.assert_array_equal(full[:4], obs["agent_pos"])  # the proxy follows every reset and step
        np.testing.assert_array_equal(frames[OBS_IMAGE][t], to_stored_frame(obs["pixels"], 32))
        np.testing.assert_array_equal(frames[OBS_STATE][t], obs["agent_pos"].astype(np.float32))
        expert = env.expert_policy.get_action(full)
        action = np.clip(expert + 0.5 * rng.standard_normal(4), -1, 1).astype(np.float32)
        np.testing.assert_array_equal(frames[ACTION][t], action)
        assert not np.allclose(frames[ACTION][t], expert)  # the noise is there
        obs, reward, *_ = env.step(action)
        assert frames["next.reward"][t, 0] == np.float32(reward)
    assert np.abs(frames[ACTION]).max() <= 1.0
    # the first frame is what a fresh LeRobot env (as lerobot-eval builds it, unwrapped) shows after reset(seed=3).
    # Last: closing a second MuJoCo EGL renderer in one process leaves the other env's frames black.
    from lerobot.envs.metaworld import MetaworldEnv

    fresh = MetaworldEnv("reach-v3", obs_type="pixels_agent_pos")
    first, _ = fresh.reset(seed=3)
    np.testing.assert_array_equal(frames[OBS_IMAGE][0], to_stored_frame(first["pixels"], 32))
    np.testing.assert_array_equal(frames[OBS_STATE][0], first["agent_pos"].astype(np.float32))
    fresh.close()


def test_clean_expert_succeeds_and_the_episode_ends_there(env):
    frames, success = run_episode(env, seed=0, noise=0.0, horizon=200, image_size=16)
    n = len(frames[ACTION])
    assert success and n < 200
    assert frames["next.done"][:, 0].tolist() == [False] * (n - 1) + [True]
    assert frames["next.success"][-1, 0] and not frames["next.success"][:-1, 0].any()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "push-v9"], "--task 'push-v9' is not a MetaWorld task of LeRobot's env; e.g. "),
        (["--task", "push-v3", "--horizon", "501"], "--horizon must be <= 500"),
        (["--task", "push-v3", "--image-size", "4"], "--image-size must be >= 8, got 4"),
        (["--task", "push-v3", "--image-size", "512"], "--image-size must be <= 480 (the rendered frames' size)"),
        (["--task", "push-v3", "--max-attempts", "0"], "--max-attempts must be >= 1, got 0"),
        (["--task", "push-v3", "--keep-failures", "--max-attempts", "3"], "--max-attempts 3 has no effect with"),
    ],
)
def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, args, message):
    from lerobot_gralp.cli import collect_main

    code = collect_main(["metaworld", *args, "--episodes", "1", "--root", str(tmp_path / "out"), "--repo-id", "l/o"])
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_writes_one_short_episode(tmp_path):
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "mw"
    proc = subprocess.run([f"{BIN}/gralp-collect", "metaworld", "--task", "reach-v3", "--episodes", "1", "--horizon",
                           "4", "--keep-failures", "--image-size", "32", "--seed", "7", "--root", str(root),
                           "--repo-id", "local/mw"], env=subprocess_env(), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ds = LeRobotDataset("local/mw", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == 4 and ds.fps == 80
    assert tuple(ds.meta.features[OBS_IMAGE]["shape"]) == (32, 32, 3)
    assert ds[0]["task"] == "Reach a goal position"
    meta = json.loads((root / "meta" / "gralp.json").read_text())
    assert meta["stats"]["seeds"] == [7] and meta["stats"]["success"] == [False]
    assert meta["render_size"] == [480, 480] and meta["image_size"] == [32, 32]


@pytest.mark.slow
def test_lerobot_eval_on_metaworld_with_a_camera_checkpoint(tmp_path):
    """One expert episode, a tiny GRALP camera checkpoint trained by lerobot-train with resize_shape, and LeRobot's
    own evaluator on LeRobot's own env (480x480 frames, resized by the policy) for one episode."""
    env = subprocess_env()
    data, out, ev = tmp_path / "mw", tmp_path / "train", tmp_path / "eval"

    def run(cmd):
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1500, cwd=REPO_ROOT)
        assert proc.returncode == 0, f"{cmd[0]} failed:\n{(proc.stdout + proc.stderr)[-4000:]}"
        return proc.stdout + proc.stderr

    run([f"{BIN}/gralp-collect", "metaworld", "--task", "reach-v3", "--episodes", "1", "--image-size", "32",
         "--root", str(data), "--repo-id", "local/mw"])
    log = run([f"{BIN}/lerobot-train", "--dataset.repo_id=local/mw", f"--dataset.root={data}",
               "--policy.type=gralp", "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
               "--steps=4", "--policy.stage1_steps=2", "--policy.stage2_steps=2", "--batch_size=4", "--num_workers=0",
               "--save_freq=4", "--log_freq=1", f"--output_dir={out}", "--policy.horizon=4",
               "--policy.planner_context=2", "--policy.resize_shape=[32,32]", "--policy.crop_shape=[28,28]"])
    assert "stage:2.000" in log
    run([f"{BIN}/lerobot-eval", f"--policy.path={out}/checkpoints/000004/pretrained_model",
         "--env.type=metaworld", "--env.task=reach-v3", "--eval.n_episodes=1", "--eval.batch_size=1",
         "--policy.device=cpu", f"--output_dir={ev}"])
    info = json.loads((ev / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
