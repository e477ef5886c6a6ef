"""End-to-end in RoboSuite: scripted demos (gralp-collect) -> lerobot-train GRALP (both stages, tiny) ->
the real ``lerobot-eval`` with ``--env.type=robosuite`` writes eval_info.json and a video."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT, subprocess_env
from test_train_cli import SMALL_POLICY

BIN = Path(sys.executable).parent


def run(cmd: list[str], timeout: int = 600) -> str:
    proc = subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{Path(cmd[0]).name} failed ({proc.returncode}):\n{log[-4000:]}"
    return log


def test_collect_train_and_lerobot_eval_in_robosuite(tmp_path):
    data, out, evals = tmp_path / "lift", tmp_path / "train", tmp_path / "eval"
    log = run([str(BIN / "gralp-collect"), "robosuite", "--task", "Lift", "--episodes", "2", "--seed", "0",
               "--root", str(data), "--repo-id", "local/lift"])
    assert "wrote 2 episodes" in log
    run([str(BIN / "lerobot-train"), "--dataset.repo_id=local/lift", f"--dataset.root={data}", "--policy.type=gralp",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--steps=4", "--batch_size=8",
         "--num_workers=0", "--save_freq=4", f"--output_dir={out}", "--policy.stage1_steps=2",
         "--policy.stage2_steps=2", *SMALL_POLICY])
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=robosuite", "--env.task=Lift",
         "--env.episode_length=12", "--env.visualization_height=64", "--env.visualization_width=64",
         "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=false", "--seed=0",
         f"--output_dir={evals}"])
    info = json.loads((evals / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["pc_success"] <= 100.0
    task = info["per_task"][0]
    assert task["task_group"] == "Lift" and len(task["metrics"]["successes"]) == 2
    videos = sorted(evals.rglob("*.mp4"))
    assert videos and all(v.stat().st_size > 0 for v in videos)

    # scripts/expert_gap.py reads the same checkpoint and dataset
    gap = REPO_ROOT / "scripts" / "expert_gap.py"
    log = run([sys.executable, str(gap), "policy", str(ckpt), "--episodes", "1", "--episode-length", "12",
               "--acting", '{"use_cem": false, "decode_starts": 1}', "--chains", "--trace", "2"])
    assert "episode 0 (seed 100000): success False, 12 steps" in log and "all 12 steps: bias [" in log
    # a plan every 2 steps (horizon 4): the traced steps 0, 2, ..., 10 are the boundaries. With one decode chain its
    # share is 0% or 100%, and the chunk's first action (the one executed there) closes the gripper exactly at 100%
    traced = re.findall(r"step +(\d+) .*policy \[([^\]]+)\].*chains closing (\d+)%", log)
    assert [int(step) for step, _, _ in traced] == [0, 2, 4, 6, 8, 10], log[-2000:]
    for _, action, share in traced:
        assert share in ("0", "100") and (float(action.split()[-1]) > 0) == (share == "100"), log[-2000:]
    # the expert keeps the gripper open in Lift's first 12 steps: all six boundaries are ones where it opens
    assert re.search(r"where the expert closes: no boundaries; opens: \d+% \((0|100)%-(0|100)%\) over 6 boundaries",
                     log), log[-2000:]
    # torch is seeded per episode: `--episodes 1 --seed S` replays episode S of a longer run, CEM's samples included
    policy = [sys.executable, str(gap), "policy", str(ckpt), "--episode-length", "6", "--trace", "1"]
    both, alone = run([*policy, "--episodes", "2"]), run([*policy, "--episodes", "1", "--seed", "100001"])
    steps = re.findall(r"^ +step .*$", both, re.M)
    assert len(steps) == 12 and steps[6:] == re.findall(r"^ +step .*$", alone, re.M), both[-2000:] + alone[-1000:]
    end = r"^ +object: lifted \d+\.\d cm at most; at the end \d\.\d{3} m from the gripper$"
    assert re.search(end, alone, re.M), alone
    # the per-phase count of closing steps is the traced gripper signs (as printed: "+0.00" is a small positive)
    closed = sum(re.search(r"policy \[([^\]]+)\]", step).group(1).split()[-1].startswith("+") for step in steps[6:])
    counts = re.search(r"policy closes the gripper, per expert phase: (.*)$", alone, re.M).group(1)
    counts = [tuple(map(int, re.fullmatch(r"\w+ (\d+)/(\d+) \(expert (\d+)\)", c).groups()))
              for c in counts.split(", ")]
    # ... out of the 6 steps, and the expert, which keeps the gripper open here, closes it on none of them
    assert [sum(column) for column in zip(*counts, strict=True)] == [closed, 6, 0], alone
    frames = json.loads((data / "meta" / "info.json").read_text())["total_frames"]
    log = run([sys.executable, str(gap), "data", "--repo-id", "local/lift", "--root", str(data)])
    assert f"{frames} frames, 2 episodes, 2 successful" in log
    # PickPlaceCan's can position sits behind its relative pose in the environment state: a successful scripted
    # demo grasps with the gripper low on the can, so the lowest height bin has frames, most of them closing
    can = tmp_path / "can"
    run([str(BIN / "gralp-collect"), "robosuite", "--task", "PickPlaceCan", "--episodes", "1", "--seed", "0",
         "--root", str(can), "--repo-id", "local/can"])
    log = run([sys.executable, str(gap), "data", "--repo-id", "local/can", "--root", str(can)])
    lowest = re.search(r"\[-1\.00, \+0\.02\) m \|   success \| +(\d+) \| [^|]+\|[^|]+\| +(\d+)%", log)
    assert lowest and int(lowest.group(1)) > 0 and int(lowest.group(2)) > 50, log[-2000:]


def _checkpoint_of(tmp_path, meta: dict, repo_id: str = "local/d"):
    """A checkpoint folder whose train_config.json names a dataset ``repo_id`` whose meta/gralp.json is ``meta``."""
    data, ckpt = tmp_path / "data", tmp_path / "ckpt"
    (data / "meta").mkdir(parents=True, exist_ok=True)
    ckpt.mkdir(exist_ok=True)
    (ckpt / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": repo_id, "root": str(data)}}))
    (data / "meta" / "gralp.json").write_text(json.dumps(meta))
    return ckpt


def test_gralp_eval_warns_when_kitchen_tasks_or_noise_differ_from_the_data(tmp_path):
    from lerobot_gralp.envs.kitchen import KitchenEnvConfig
    from lerobot_gralp.eval_cli import adopt_data_noise, kitchen_data_mismatches

    mixed = ["microwave", "kettle", "bottom burner", "light switch"]  # D4RL kitchen-mixed
    d4rl_noise = {"robot": 0.1, "object": 0.1}
    ckpt = _checkpoint_of(tmp_path, {"kitchen_tasks": mixed, "observation_noise": d4rl_noise}, "local/km")
    [warning] = kitchen_data_mismatches(ckpt, KitchenEnvConfig(task="complete"))
    assert "local/km" in warning and "bottom burner" in warning and "--env.task=complete" in warning
    assert "slide cabinet" in warning  # what 'complete' evaluates
    assert kitchen_data_mismatches(ckpt, KitchenEnvConfig(task="mixed")) == []
    _checkpoint_of(tmp_path, {"kitchen_tasks": [mixed, mixed[:2]]}, "local/km")
    assert len(kitchen_data_mismatches(ckpt, KitchenEnvConfig(task="mixed"))) == 1  # one of two task sets differs
    minari_noise = {"robot": 0.01, "object": 0.0005, "from": "FrankaKitchen-v1's defaults"}
    _checkpoint_of(tmp_path, {"kitchen_tasks": mixed, "observation_noise": minari_noise}, "local/km")
    [warning] = kitchen_data_mismatches(ckpt, KitchenEnvConfig(task="mixed"))
    assert "robot 0.01 / object 0.0005" in warning and "robot 0.1 / object 0.1" in warning
    assert "--env.robot_noise_ratio=0.01 --env.object_noise_ratio=0.0005" in warning
    matched = KitchenEnvConfig(task="mixed", robot_noise_ratio=0.01, object_noise_ratio=0.0005)
    assert kitchen_data_mismatches(ckpt, matched) == []
    unset = KitchenEnvConfig(task="mixed")  # no ratios on the command line: the data's are taken
    assert adopt_data_noise(ckpt, unset) and (unset.robot_noise_ratio, unset.object_noise_ratio) == (0.01, 0.0005)
    assert kitchen_data_mismatches(ckpt, unset) == [] and unset.gym_kwargs["robot_noise_ratio"] == 0.01
    explicit = KitchenEnvConfig(task="mixed", robot_noise_ratio=0.1)  # an explicit ratio is kept, and warned about
    assert not adopt_data_noise(ckpt, explicit) and len(kitchen_data_mismatches(ckpt, explicit)) == 1
    assert kitchen_data_mismatches(tmp_path / "no-ckpt", KitchenEnvConfig()) == []  # nothing to compare with


def test_gralp_eval_warns_when_robosuite_task_controller_or_rate_differ_from_the_data(tmp_path):
    from lerobot_gralp.data import robosuite_common as rc
    from lerobot_gralp.envs.robosuite import RobosuiteEnvConfig
    from lerobot_gralp.eval_cli import robosuite_data_mismatches

    arm = rc.arm_settings(rc.controller_configs())
    assert arm["type"] == "OSC_POSE" and arm["kp"] == 150  # RoboSuite 1.5's default OSC_POSE gains
    same = {"task": "Lift", "robot": "Panda", "control_freq": 20, "arm_controller": arm}
    lift = RobosuiteEnvConfig(task="Lift")
    assert robosuite_data_mismatches(_checkpoint_of(tmp_path, same), lift) == []
    [warning] = robosuite_data_mismatches(_checkpoint_of(tmp_path, {**same, "control_freq": 10}), lift)
    assert "local/d" in warning and "control_freq is 10" in warning and "is 20" in warning
    assert "--env.fps=10" in warning
    assert robosuite_data_mismatches(_checkpoint_of(tmp_path, {**same, "control_freq": 10}),
                                     RobosuiteEnvConfig(task="Lift", fps=10)) == []
    [warning] = robosuite_data_mismatches(_checkpoint_of(tmp_path, {**same, "arm_controller": {**arm, "kp": 100}}),
                                          lift)
    assert "controller.kp is 100" in warning and "is 150" in warning
    [warning] = robosuite_data_mismatches(_checkpoint_of(tmp_path, {**same, "task": "PickPlaceCan"}), lift)
    assert "task 'PickPlaceCan'" in warning and "--env.task='Lift'" in warning
    [warning] = robosuite_data_mismatches(_checkpoint_of(tmp_path, {**same, "robot": "Sawyer"}), lift)
    assert "robot 'Sawyer'" in warning and "--env.robot='Panda'" in warning
    # a robomimic conversion made before arm_controller was recorded: read from the env_args it keeps
    robomimic = {"task": "Lift", "env_args": {"env_kwargs": {"control_freq": 10, "controller_configs": {
        "body_parts": {"right": {**arm, "kp": 100}}}}}}
    warnings = robosuite_data_mismatches(_checkpoint_of(tmp_path, robomimic), lift)
    assert len(warnings) == 2 and "control_freq is 10" in warnings[0] and "controller.kp is 100" in warnings[1]
    # gralp-collect's meta before arm_controller: compared by the controller's name
    old = {"task": "Lift", "robot": "Panda", "controller": "OSC_POSE", "control_freq": 20}
    assert robosuite_data_mismatches(_checkpoint_of(tmp_path, old), lift) == []
    warnings = robosuite_data_mismatches(_checkpoint_of(tmp_path, old),
                                         RobosuiteEnvConfig(task="Lift", controller="OSC_POSITION"))
    assert any("controller.type is 'OSC_POSE'" in w and "'OSC_POSITION'" in w and "--env.controller=OSC_POSE" in w
               for w in warnings), warnings
    assert robosuite_data_mismatches(tmp_path / "no-ckpt", lift) == []  # nothing to compare with


@pytest.mark.parametrize("env", ["kitchen", "robosuite"])
def test_gralp_eval_logs_the_data_warnings_before_it_evaluates(tmp_path, monkeypatch, caplog, env):
    """``gralp-eval`` itself runs the checks above and logs their warnings before LeRobot's ``eval_main``
    (stubbed here: the rollouts are not what is tested)."""
    import logging

    import lerobot.scripts.lerobot_eval as lerobot_eval
    from lerobot.configs.eval import EvalPipelineConfig

    from lerobot_gralp.configuration_gralp import GralpConfig
    from lerobot_gralp.envs.kitchen import KitchenEnvConfig
    from lerobot_gralp.envs.robosuite import RobosuiteEnvConfig
    from lerobot_gralp.eval_cli import gralp_eval

    if env == "kitchen":
        meta = {"kitchen_tasks": ["microwave", "kettle", "bottom burner", "light switch"]}
        env_cfg, expected = KitchenEnvConfig(task="complete"), ("bottom burner", "--env.task=complete")
    else:
        meta = {"task": "Lift", "control_freq": 10}
        env_cfg, expected = RobosuiteEnvConfig(task="Lift"), ("control_freq is 10", "--env.fps=10")
    ckpt = _checkpoint_of(tmp_path, meta)
    seen = []

    def eval_main(cfg):
        seen.append([r.getMessage() for r in caplog.records if r.levelno == logging.WARNING])
        raise SystemExit(0)  # stop before the score file: no rollouts ran

    monkeypatch.setattr(lerobot_eval, "eval_main", eval_main)
    monkeypatch.setattr(sys, "argv", ["gralp-eval"])
    policy = GralpConfig()
    policy.pretrained_path = ckpt
    cfg = EvalPipelineConfig(env=env_cfg, policy=policy, output_dir=tmp_path / "out")
    with caplog.at_level(logging.WARNING), pytest.raises(SystemExit):
        gralp_eval(cfg)
    [warnings] = seen
    assert any(all(e in w for e in expected) for w in warnings), warnings
