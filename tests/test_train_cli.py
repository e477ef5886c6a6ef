"""End-to-end: the real ``lerobot-train`` console script trains GRALP (found by plugin discovery alone)
across the stage switch, in one process and in two (``accelerate launch``, gloo on the CPU), resumes exactly
from a checkpoint of either stage, pushes through LeRobot's Hub path, and the checkpoint loads back with
``from_pretrained``."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO_ROOT, subprocess_env
from safetensors.torch import load_file
from synthetic import write_synthetic_dataset

BIN = Path(sys.executable).parent
SMALL_POLICY = [
    "--policy.horizon=4", "--policy.planner_context=2", "--policy.latent_dim=4",
    "--policy.encoder_hidden_dim=32", "--policy.prior_hidden_dim=32", "--policy.decoder_hidden_dim=64",
    "--policy.film_embed_dim=32", "--policy.critic_hidden_dim=32", "--policy.planner_layers=2",
    "--policy.planner_heads=2", "--policy.planner_dim=32", "--policy.num_train_timesteps=20",
    "--policy.num_inference_steps=4", "--policy.cem_population=16",
]


def train_args(data: Path, out: Path, steps: int = 6, stage1: int = 3, save_freq: int = 2) -> list[str]:
    return [
        "--dataset.repo_id=local/synthetic", f"--dataset.root={data}", "--policy.type=gralp",
        "--policy.device=cpu", "--wandb.enable=false", f"--steps={steps}", "--batch_size=8",
        "--num_workers=0", f"--save_freq={save_freq}", f"--output_dir={out}", "--log_freq=1", "--seed=7",
        f"--policy.stage1_steps={stage1}", f"--policy.stage2_steps={steps - stage1}", *SMALL_POLICY,
    ]


def run(cmd: list[str], timeout: int = 600) -> str:
    proc = subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=timeout,
                          cwd=REPO_ROOT)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{cmd[0]} failed ({proc.returncode}):\n{log[-4000:]}"
    return log


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "synthetic"
    write_synthetic_dataset(root, n_episodes=8)
    return root


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "full"
    log = run([str(BIN / "lerobot-train"), *train_args(dataset, out), "--policy.push_to_hub=false"])
    assert "stage:1.000" in log and "stage:2.000" in log, log[-3000:]
    return out


def test_lerobot_train_discovers_gralp_and_crosses_the_stage_switch(trained):
    ckpt = trained / "checkpoints" / "last" / "pretrained_model"
    assert {"config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json",
            "policy_postprocessor.json"} <= {p.name for p in ckpt.iterdir()}
    weights = load_file(ckpt / "model.safetensors")
    assert int(weights["train_step"]) == 6
    # The target critic moved away from its initial copy (Polyak updates in stage 2).
    assert not torch.equal(weights["critic.q1.0.weight"], weights["critic_target.q1.0.weight"])


def _resume(trained: Path, step: int, out: Path, launcher: tuple[str, ...] = ()) -> str:
    """Resume ``lerobot-train`` (under ``launcher``, if given) in a fresh ``out`` from the fixture run's
    checkpoint ``step`` (as after an interruption there) up to the same total steps; the run's log."""
    name = f"{step:06d}"
    (out / "checkpoints").mkdir(parents=True)
    shutil.copytree(trained / "checkpoints" / name, out / "checkpoints" / name)
    (out / "checkpoints" / "last").symlink_to(name)
    config = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    return run([*launcher, str(BIN / "lerobot-train"), "--resume=true", f"--config_path={config}",
                f"--output_dir={out}"])


def _logged_stages(log: str) -> dict[int, float]:
    """The ``stage`` metric of every training step in a ``lerobot-train`` log (``step:N ... stage:S``)."""
    return {int(m[1]): float(m[2]) for m in re.finditer(r"step:(\d+) [^\n]*?stage:([0-9.]+)", log)}


def _assert_final_weights_equal(trained: Path, resumed: Path) -> None:
    a = load_file(trained / "checkpoints" / "000006" / "pretrained_model" / "model.safetensors")
    b = load_file(resumed / "checkpoints" / "000006" / "pretrained_model" / "model.safetensors")
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_resume_mid_stage2_reproduces_the_uninterrupted_run(trained, tmp_path):
    log = _resume(trained, 4, tmp_path / "resumed")
    assert _logged_stages(log) == {5: 2.0, 6: 2.0}, log[-3000:]
    _assert_final_weights_equal(trained, tmp_path / "resumed")


def test_resume_in_stage1_crosses_the_stage_switch_and_reproduces_the_uninterrupted_run(trained, tmp_path):
    """Resumed from a stage-1 checkpoint (step 2 of stage1_steps=3), the run finishes stage 1, switches to
    stage 2 at the same step as the uninterrupted run (the step counter is a checkpointed buffer) and ends
    with bitwise the same weights."""
    ckpt = trained / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors"
    assert int(load_file(ckpt)["train_step"]) == 2
    log = _resume(trained, 2, tmp_path / "resumed")
    assert "step:3 " in log and "step:2 " not in log
    assert _logged_stages(log) == {3: 1.0, 4: 2.0, 5: 2.0, 6: 2.0}, log[-3000:]
    _assert_final_weights_equal(trained, tmp_path / "resumed")


def two_processes() -> tuple[str, ...]:
    """``accelerate launch`` of two training processes on this machine, as README's multi-GPU command. On a
    machine without GPUs ``--multi_gpu`` starts two CPU processes on gloo (``--cpu --num_processes 2`` would
    start only one)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return (str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
            "--mixed_precision=no", "--dynamo_backend=no", f"--main_process_port={port}")


@pytest.fixture(scope="module")
def trained_2proc(dataset, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("runs") / "two_processes"
    log = run([*two_processes(), str(BIN / "lerobot-train"), *train_args(dataset, out), "--policy.push_to_hub=false"])
    return out, log


def test_two_processes_train_across_the_stage_switch(trained_2proc):
    """Two ranks ran (the global batch is 2 x 8 from the first step: rank 0 alone could not log 16 samples a
    step) and both stages ran under DDP, switching at the configured step (the parameters idle in one stage
    break nothing: LeRobot wraps with find_unused_parameters=True)."""
    out, log = trained_2proc
    assert "Effective batch size: 8 x 2 = 16" in log, log[-3000:]
    assert re.search(r"step:1 smpl:16 ", log) and re.search(r"step:6 smpl:96 ", log), log[-3000:]
    assert _logged_stages(log) == {1: 1.0, 2: 1.0, 3: 1.0, 4: 2.0, 5: 2.0, 6: 2.0}, log[-3000:]
    two = load_file(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert int(two["train_step"]) == 6
    assert not torch.equal(two["critic.q1.0.weight"], two["critic_target.q1.0.weight"])


@pytest.mark.parametrize("step", [2, 4])
def test_two_processes_resume_and_reproduce_the_uninterrupted_run(trained_2proc, tmp_path, step):
    """Resumed with two processes from a checkpoint of either stage, the run ends with bitwise the weights of
    the uninterrupted two-process run (every rank restores the same RNG state and its shard of the data)."""
    out, _ = trained_2proc
    log = _resume(out, step, tmp_path / "resumed", launcher=two_processes())
    assert "Effective batch size: 8 x 2 = 16" in log, log[-3000:]
    assert _logged_stages(log) == {s: 1.0 if s <= 3 else 2.0 for s in range(step + 1, 7)}, log[-3000:]
    _assert_final_weights_equal(out, tmp_path / "resumed")


def _load_and_act(path: Path) -> torch.Tensor:
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gralp.modeling_gralp import GralpPolicy

    policy = GralpPolicy.from_pretrained(path)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    actions = []
    for _ in range(6):
        obs = {"observation.state": torch.randn(4, generator=g),
               "observation.environment_state": torch.randn(2, generator=g)}
        actions.append(post(policy.select_action(pre(obs))))
    return torch.stack(actions)


def test_checkpoint_loads_with_from_pretrained_and_acts(trained):
    actions = _load_and_act(trained / "checkpoints" / "last" / "pretrained_model")
    assert actions.shape == (6, 1, 2) and torch.isfinite(actions).all()


def test_push_to_hub_uses_lerobots_upload_path(dataset, tmp_path):
    hub = tmp_path / "hub"
    out = tmp_path / "run"
    run([sys.executable, str(REPO_ROOT / "tests" / "offline_hub_train.py"), str(hub),
         *train_args(dataset, out, steps=4, stage1=2, save_freq=4),
         "--policy.push_to_hub=true", "--policy.repo_id=someone/gralp-synthetic"])
    pushed = hub / "someone" / "gralp-synthetic"
    names = {p.name for p in pushed.iterdir()}
    assert {"config.json", "model.safetensors", "train_config.json", "README.md",
            "policy_preprocessor.json", "policy_postprocessor.json"} <= names, names
    torch.testing.assert_close(
        _load_and_act(pushed), _load_and_act(out / "checkpoints" / "last" / "pretrained_model"), rtol=0, atol=0
    )
