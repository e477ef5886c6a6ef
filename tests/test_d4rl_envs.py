"""Adroit and Kitchen envs: gymnasium's env checker, layout identity with the converters, seeding, D4RL
reward / termination / success, rendering, LeRobot vector envs, normalized scores and ``gralp-eval``."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import REPO_ROOT, subprocess_env

from lerobot_gralp.data.layout import KITCHEN_TASK_TEXT, kitchen_from_d4rl, kitchen_from_gymnasium
from lerobot_gralp.envs import scores
from lerobot_gralp.envs.adroit import AdroitEnvConfig
from lerobot_gralp.envs.d4rl_envs import AdroitD4RLEnv, KitchenD4RLEnv, d4rl_adroit_reward, register_envs
from lerobot_gralp.envs.d4rl_specs import CONTROL_DT, KITCHEN_OBS_ELEMENT_GOALS, KITCHEN_OBS_ELEMENT_INDICES, TASKS
from lerobot_gralp.envs.kitchen import KitchenEnvConfig

BIN = Path(sys.executable).parent
ADROIT = ("pen", "door", "hammer", "relocate")


def raw_env(gym_id: str, **kwargs):
    """The plain gymnasium-robotics env (what the D4RL envs wrap), for comparisons."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(gym_id, disable_env_checker=True, **kwargs).unwrapped


# ----------------------------------------------------------------------------------------------
# API
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("gym_id", ["gralp/AdroitPen-v0", "gralp/AdroitDoor-v0", "gralp/AdroitHammer-v0",
                                    "gralp/AdroitRelocate-v0", "gralp/Kitchen-v0"])
def test_env_checker(gym_id):
    from gymnasium.utils.env_checker import check_env

    register_envs()
    env = gym.make(gym_id, width=32, height=32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # has a spec: also checks seeded-reset determinism and render modes
    env.close()
    messages = [str(w.message) for w in caught if "gymnasium" in w.filename or "WARN" in str(w.message)]
    unexpected = [m for m in messages if "infinity" not in m]  # unbounded state Boxes are intended
    assert not unexpected, unexpected


@pytest.mark.parametrize("task", ADROIT)
def test_adroit_spaces_horizon_and_rate(task):
    env = AdroitD4RLEnv(task, render_mode=None)
    obs, info = env.reset(seed=0)
    assert env.observation_space["agent_pos"].dtype == np.float32 and obs["agent_pos"].dtype == np.float32
    assert env.action_space.dtype == np.float32
    assert env._max_episode_steps == {"pen": 100}.get(task, 200)  # D4RL, not gymnasium-robotics' 200 for pen
    assert env.sim.dt == pytest.approx(CONTROL_DT["adroit"])
    assert TASKS[task].fps == round(1 / env.sim.dt) == env.metadata["render_fps"]
    assert info == {"is_success": False, "goal_achieved": False, "goal_achieved_steps": 0}
    env.close()


def test_kitchen_rate_and_task():
    env = KitchenD4RLEnv(render_mode=None)
    assert env.sim.robot_env.dt == pytest.approx(CONTROL_DT["kitchen"])
    assert TASKS["kitchen"].fps == int(round(1 / env.sim.robot_env.dt)) == env.metadata["render_fps"] == 12
    assert env.tasks == ("microwave", "kettle", "light switch", "slide cabinet")
    assert env.task_description == KITCHEN_TASK_TEXT and env._max_episode_steps == 280
    assert KitchenD4RLEnv("mixed", render_mode=None).tasks == ("microwave", "kettle", "bottom burner", "light switch")
    with pytest.raises(ValueError, match="unknown kitchen task"):
        KitchenD4RLEnv("all")
    env.close()


# ----------------------------------------------------------------------------------------------
# Observation layout = the converters' layout for the same simulator state
# ----------------------------------------------------------------------------------------------
def test_adroit_obs_equals_converted_frames_for_the_same_state(fx, tmp_path):
    """The env's agent_pos equals the converted observation.state of a D4RL pen file (1) at each episode
    start, with the simulator restored from the file's infos/{qpos,qvel,desired_orien} (D4RL's
    set_env_state), and (2) on every frame when the file's seeds and actions are replayed."""
    import h5py
    from lerobot.datasets import LeRobotDataset

    from lerobot_gralp.data import d4rl as d4rl_conv

    d4rl_conv.convert(fx / "d4rl" / "pen.hdf5", "pen", repo_id="local/pen", root=tmp_path / "pen")
    frames = LeRobotDataset("local/pen", root=tmp_path / "pen").hf_dataset.with_format("numpy")
    converted, actions = np.asarray(frames["observation.state"]), np.asarray(frames["action"])
    manifest = json.loads((fx / "manifest.json").read_text())["d4rl"]["pen"]
    starts = np.cumsum([0, *manifest["lengths"][:-1]])
    with h5py.File(fx / "d4rl" / "pen.hdf5") as f:
        qpos, qvel, orien = (f[f"infos/{k}"][()].astype(np.float64) for k in ("qpos", "qvel", "desired_orien"))
    env = AdroitD4RLEnv("pen", render_mode=None)
    for i in starts:  # reset states (after a step MuJoCo's kinematics lag qpos by one substep)
        state = {"qpos": qpos[i], "qvel": qvel[i], "desired_orien": orien[i]}
        obs, _ = env.reset(options={"initial_state_dict": state})
        np.testing.assert_allclose(obs["agent_pos"], converted[i], atol=1e-6)  # states were stored as float32
    for start, length, seed in zip(starts, manifest["lengths"], manifest["seeds"], strict=True):
        obs, _ = env.reset(seed=seed)
        for t in range(length):
            np.testing.assert_array_equal(obs["agent_pos"], converted[start + t])
            obs, *_ = env.step(actions[start + t])
    env.close()


def test_kitchen_obs_equals_both_converter_layouts_for_the_same_state():
    env = KitchenD4RLEnv(observation_noise=False, render_mode=None)
    raw = raw_env("FrankaKitchen-v1", robot_noise_ratio=0.0, object_noise_ratio=0.0)
    env.reset(seed=3)
    raw.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 9).astype(np.float32)
        obs, *_ = env.step(a)
        raw_obs, *_ = raw.step(a)
        qpos = env.sim.data.qpos
        d4rl60 = np.concatenate([qpos[:9], qpos[9:30], env._goal])  # D4RL's layout, built from the sim state
        for state, env_state in (kitchen_from_d4rl(d4rl60), kitchen_from_gymnasium(raw_obs["observation"]),
                                 kitchen_from_d4rl(env.d4rl_observation())):
            np.testing.assert_array_equal(obs["agent_pos"], state)
            np.testing.assert_array_equal(obs["environment_state"], env_state)
    env.close()
    raw.close()


def test_kitchen_observation_noise_is_d4rls():
    env = KitchenD4RLEnv(render_mode=None)
    obs, _ = env.reset(seed=1)
    clean = env.sim.data.qpos.copy()
    robot_err = obs["agent_pos"] - clean[:9]
    obj_err = obs["environment_state"] - clean[9:30]
    assert 0 < np.abs(robot_err).max() <= 0.01 + 1e-6  # 0.1 (ratio) x 0.1 (pos_noise_amp)
    bound = 0.1 * np.array([0.005] * 2 + [0.0005] * 6 + [0.005] * 3 + [0.1] * 3 + [0.005] * 3 + [0.1] * 3 + [0.005])
    assert np.all(np.abs(obj_err) <= bound + 1e-6) and np.abs(obj_err).max() > 1e-3
    env.close()


def test_kitchen_noise_ratios_scale_the_noise():
    """The ratios set the noise's scale: 10x smaller ratios give exactly 10x smaller errors for the same
    seed (the uniform draws are the same), and 0 gives the clean state."""
    errors = {}
    for ratios in ((0.1, 0.1), (0.01, 0.01), (0.0, 0.0)):
        env = KitchenD4RLEnv(render_mode=None, robot_noise_ratio=ratios[0], object_noise_ratio=ratios[1])
        obs, _ = env.reset(seed=1)
        clean = env.sim.data.qpos.copy()
        errors[ratios] = (obs["agent_pos"] - clean[:9], obs["environment_state"] - clean[9:30])
        env.close()
    for big, small in zip(errors[(0.1, 0.1)], errors[(0.01, 0.01)], strict=True):
        np.testing.assert_allclose(small, big / 10, atol=2e-7)
    assert all(np.abs(e).max() < 1e-6 for e in errors[(0.0, 0.0)])
    from lerobot_gralp.envs.d4rl_specs import kitchen_noise_ratios

    assert kitchen_noise_ratios(True) == (0.1, 0.1) and kitchen_noise_ratios(False, 0.5, 0.5) == (0.0, 0.0)
    with pytest.raises(ValueError, match=">= 0"):
        kitchen_noise_ratios(True, -0.1)


# ----------------------------------------------------------------------------------------------
# Seeding
# ----------------------------------------------------------------------------------------------
def _rollout(env, seed: int, steps: int = 6):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    traj = [np.concatenate([v.ravel() for v in obs.values()])]
    rewards = []
    for _ in range(steps):
        obs, r, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        traj.append(np.concatenate([v.ravel() for v in obs.values()]))
        rewards.append(r)
    return np.stack(traj), np.asarray(rewards)


@pytest.mark.parametrize("make", [lambda: AdroitD4RLEnv("door", render_mode=None),
                                  lambda: AdroitD4RLEnv("pen", render_mode=None),
                                  lambda: KitchenD4RLEnv(render_mode=None)], ids=["door", "pen", "kitchen"])
def test_seeding_is_reproducible(make):
    env_a, env_b = make(), make()
    a0, ra0 = _rollout(env_a, 5)
    b0, rb0 = _rollout(env_b, 5)  # another instance
    a1, ra1 = _rollout(env_a, 5)  # the same instance again
    np.testing.assert_array_equal(a0, b0)
    np.testing.assert_array_equal(a0, a1)
    np.testing.assert_array_equal(ra0, rb0)
    c0, _ = _rollout(env_a, 6)
    assert not np.array_equal(a0[0], c0[0])  # another seed, another initial state (goal / door / noise)
    env_a.close()
    env_b.close()


# ----------------------------------------------------------------------------------------------
# D4RL reward, termination, success
# ----------------------------------------------------------------------------------------------
HAND_TO_OBJECT = {
    "door": lambda e: np.linalg.norm(e.data.site_xpos[e.grasp_site_id] - e.data.site_xpos[e.handle_site_id]),
    "hammer": lambda e: np.linalg.norm(e.data.site_xpos[e.S_grasp_site_id] - e.data.xpos[e.obj_body_id]),
    "relocate": lambda e: np.linalg.norm(e.data.site_xpos[e.S_grasp_site_id] - e.data.xpos[e.obj_body_id]),
}


@pytest.mark.parametrize("task", ADROIT)
def test_d4rl_reward_vs_gymnasium_robotics(task):
    """D4RL subtracts 0.1 |palm - object| where gymnasium-robotics v1 adds it (door, hammer, relocate);
    pen is identical. The Minari converter's correction from the next observation agrees."""
    from lerobot_gralp.data.minari import hand_to_object_distance

    env = raw_env(TASKS[task].gym_id)
    env.reset(seed=4)
    rng = np.random.default_rng(4)
    for _ in range(15):
        obs, r_gym, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        r_d4rl, _, _ = d4rl_adroit_reward(task, env)
        if task == "pen":
            assert r_d4rl == pytest.approx(r_gym)
        else:
            d = HAND_TO_OBJECT[task](env)
            assert r_d4rl == pytest.approx(r_gym - 0.2 * d, abs=1e-9) and d > 0
            assert hand_to_object_distance(task, obs[None])[0] == pytest.approx(d, abs=1e-9)
    env.close()


def test_pen_terminates_when_dropped_like_d4rl():
    env = AdroitD4RLEnv("pen", render_mode=None)
    raw = raw_env("AdroitHandPen-v1")
    env.reset(seed=0)
    raw.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        a = np.clip(rng.normal(0, 1.5, 24), -1, 1).astype(np.float32)
        _, r, term, trunc, _ = env.step(a)
        _, r_raw, term_raw, _, _ = raw.step(a)
        assert not term_raw
        if term:
            assert env.sim.data.xpos[env.sim.obj_body_id][2] < 0.075 and r == pytest.approx(r_raw)
            assert r < -4  # includes D4RL's -5 drop penalty
            break
    else:
        pytest.fail("the pen never dropped")
    env.close()
    raw.close()


@pytest.mark.parametrize("task,threshold", [("door", 25), ("relocate", 25)])
def test_adroit_success_needs_more_than_threshold_goal_steps(task, threshold):
    env = AdroitD4RLEnv(task, max_episode_steps=40, render_mode=None)
    env.reset(seed=0)
    state = env.sim.get_env_state()
    if task == "door":
        qpos = state["qpos"].copy()
        qpos[env.sim.door_hinge_addrs] = 1.5  # door open
        state = dict(state, qpos=qpos)
    else:
        state = {k: state[k] for k in ("qpos", "qvel", "obj_pos")}
        state["target_pos"] = state["obj_pos"].copy()  # target where the ball lies
    env.reset(seed=0, options={"initial_state_dict": state})
    flags = []
    for t in range(40):
        _, _, term, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert info["goal_achieved"], f"goal lost at step {t}"
        flags.append(info["is_success"])
        assert not term and trunc == (t == 39)
    assert flags.index(True) == threshold  # goal held on threshold + 1 steps: "> threshold"
    assert all(flags[threshold:])
    env.close()


def _set_kitchen(env, elements) -> None:
    qpos, qvel = env.sim.data.qpos.copy(), np.zeros_like(env.sim.data.qvel)
    for e in elements:
        qpos[KITCHEN_OBS_ELEMENT_INDICES[e]] = KITCHEN_OBS_ELEMENT_GOALS[e]
    env.sim.robot_env.set_state(qpos, qvel)


def test_kitchen_reward_counts_each_subtask_once():
    env = KitchenD4RLEnv(observation_noise=False, render_mode=None)
    env.reset(seed=0)
    _set_kitchen(env, ["microwave"])
    zero = np.zeros(9, np.float32)
    _, r1, term1, _, info1 = env.step(zero)
    _, r2, term2, _, info2 = env.step(zero)
    assert (r1, term1, info1) == (1.0, False, {"is_success": False, "tasks_completed": 1})
    assert (r2, term2, info2["tasks_completed"]) == (0.0, False, 1)  # completed subtasks are removed
    _set_kitchen(env, ["kettle", "light switch", "slide cabinet", "bottom burner"])  # burner is not a task
    _, r3, term3, _, info3 = env.step(zero)
    assert (r3, term3, info3) == (3.0, True, {"is_success": True, "tasks_completed": 4})
    env.close()


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("make", [lambda: AdroitD4RLEnv("hammer", width=48, height=40),
                                  lambda: KitchenD4RLEnv(width=48, height=40)], ids=["hammer", "kitchen"])
def test_render_shape(make):
    env = make()
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (40, 48, 3) and frame.dtype == np.uint8 and frame.std() > 1
    assert not env.sim.model.light_castshadow.any()  # fast_render (default): no shadows
    env.close()


def test_fast_render_changes_pictures_not_physics():
    fast, full = AdroitD4RLEnv("door", width=32, height=32), AdroitD4RLEnv("door", width=32, height=32,
                                                                          fast_render=False)
    assert full.sim.model.light_castshadow.any()
    traj_fast, r_fast = _rollout(fast, 9)
    traj_full, r_full = _rollout(full, 9)
    np.testing.assert_array_equal(traj_fast, traj_full)
    np.testing.assert_array_equal(r_fast, r_full)
    assert not np.array_equal(fast.render(), full.render())
    fast.close()
    full.close()


# ----------------------------------------------------------------------------------------------
# LeRobot configs and vector envs
# ----------------------------------------------------------------------------------------------
def test_configs_are_registered_and_light():
    code = ("import sys, lerobot_gralp; from lerobot.envs.configs import EnvConfig; "
            "c = EnvConfig.get_known_choices(); assert 'adroit' in c and 'kitchen' in c; "
            "assert 'mujoco' not in sys.modules and 'gymnasium_robotics' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], env=subprocess_env(), check=True, timeout=120)
    assert AdroitEnvConfig(task="pen").episode_length == 100
    assert AdroitEnvConfig(task="relocate").episode_length == 200
    assert AdroitEnvConfig(task="door", episode_length=50).episode_length == 50
    with pytest.raises(ValueError, match="unknown Adroit task"):
        AdroitEnvConfig(task="cheetah")
    with pytest.raises(ValueError, match="unknown kitchen task"):
        KitchenEnvConfig(task="hinge")


@pytest.mark.parametrize("cfg,shapes", [
    (AdroitEnvConfig(task="pen", render_width=32, render_height=32), {"observation.state": 45}),
    (KitchenEnvConfig(render_width=32, render_height=32),
     {"observation.state": 9, "observation.environment_state": 21}),
], ids=["adroit", "kitchen"])
def test_make_env_gives_lerobot_observations(cfg, shapes):
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    envs = make_env(cfg, n_envs=2, use_async_envs=False)
    vec = envs[cfg.type][0]
    obs, _ = vec.reset(seed=[0, 1])
    batch = preprocess_observation(obs)
    assert {k: tuple(v.shape) for k, v in batch.items()} == {k: (2, d) for k, d in shapes.items()}
    obs_again, _ = vec.reset(seed=[0, 1])
    for k in obs:
        np.testing.assert_array_equal(obs[k], obs_again[k])  # same seeds, same initial states
    assert vec.call("_max_episode_steps")[0] == cfg.episode_length
    assert vec.call("task_description")[0]
    assert vec.unwrapped.metadata["render_fps"] == cfg.fps
    assert vec.envs[0].render().shape == (32, 32, 3)
    features = env_to_policy_features(cfg)
    assert {k: v.shape for k, v in features.items() if k != "action"} == {k: (d,) for k, d in shapes.items()}
    vec.close()


def test_vector_env_zero_reward_after_early_end():
    """A sub-env that ended (here: a dropped pen) adds 0 on the next step, where lerobot-eval still
    counts one reward past the end."""
    from lerobot.envs.factory import make_env

    vec = make_env(AdroitEnvConfig(task="pen"), n_envs=1)["adroit"][0]
    vec.reset(seed=[0])
    rng = np.random.default_rng(0)
    for _ in range(100):
        _, r, term, _, _ = vec.step(np.clip(rng.normal(0, 1.5, (1, 24)), -1, 1).astype(np.float32))
        if term[0]:
            break
    assert term[0]
    _, r_after, *_ = vec.step(np.zeros((1, 24), np.float32))
    assert r_after[0] == 0.0
    vec.close()


# ----------------------------------------------------------------------------------------------
# Normalized scores
# ----------------------------------------------------------------------------------------------
def test_normalized_score_math():
    assert scores.normalized_score("pen", 96.262799) == pytest.approx(0.0)
    assert scores.normalized_score("pen", 3076.8331017826877) == pytest.approx(100.0)
    door_mid = (-56.512833 + 2880.5693087298737) / 2
    assert scores.normalized_score("door", door_mid) == pytest.approx(50.0)
    np.testing.assert_allclose(scores.normalized_score("kitchen", [0, 1, 2, 4]), [0, 25, 50, 100])
    summary = scores.score_summary("kitchen", [1.0, 3.0], [False, False])
    assert summary["normalized_score"] == 50.0 and summary["mean_subtasks_completed"] == 2.0
    assert [e["subtasks_completed"] for e in summary["per_episode"]] == [1, 3]
    assert scores.d4rl_env_of("adroit", "hammer") == "hammer" and scores.d4rl_env_of("kitchen", "mixed") == "kitchen"
    with pytest.raises(ValueError):
        scores.d4rl_env_of("robosuite", "Lift")


def test_score_file_from_eval_info(tmp_path):
    info = {"per_task": [{"task_group": "adroit", "task_id": 0,
                          "metrics": {"sum_rewards": [96.262799, 3076.8331017826877, 1586.548],
                                      "max_rewards": [1, 2, 3],
                                      "successes": [False, True, True], "video_paths": []}}],
            "per_group": {}, "overall": {}}
    (tmp_path / "eval_info.json").write_text(json.dumps(info))
    assert scores.main([str(tmp_path), "--env", "pen"]) == 0
    out = json.loads((tmp_path / "d4rl_score.json").read_text())
    assert out["n_episodes"] == 3 and out["pc_success"] == pytest.approx(200 / 3)
    assert [round(e["normalized_score"], 3) for e in out["per_episode"]] == [0.0, 100.0, 50.0]
    assert out["normalized_score"] == pytest.approx(50.0, abs=1e-3)
    assert scores.main([str(tmp_path / "nowhere"), "--env", "pen"]) == 2


def _gralp_eval_untrained(yaml_name: str, out: Path, episode_length: int, size: int):
    """Run the real ``gralp-eval`` console script with an env yaml and an untrained GRALP, 2 episodes in a batch
    of 2; returns (stdout, eval_info.json, d4rl_score.json, per-episode returns from eval_info)."""
    cmd = [str(BIN / "gralp-eval"), f"--config_path={REPO_ROOT / 'configs' / 'env' / yaml_name}",
           "--policy.type=gralp", "--policy.device=cpu", f"--env.episode_length={episode_length}",
           f"--env.render_width={size}", f"--env.render_height={size}", "--eval.n_episodes=2", "--eval.batch_size=2",
           f"--output_dir={out}"]
    proc = subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    score = json.loads((out / "d4rl_score.json").read_text())
    return proc.stdout, info, score, info["per_task"][0]["metrics"]["sum_rewards"]


def test_gralp_eval_writes_eval_info_video_and_d4rl_score(tmp_path):
    """The real console script: LeRobot's eval with the adroit config (from the yaml), 2 episodes, batch 2."""
    out = tmp_path / "eval"
    stdout, info, score, returns = _gralp_eval_untrained("adroit_pen.yaml", out, episode_length=8, size=48)
    assert score["env"] == "pen" and score["n_episodes"] == 2
    assert [e["return"] for e in score["per_episode"]] == pytest.approx(returns)
    assert score["normalized_score"] == pytest.approx(float(np.mean(scores.normalized_score("pen", returns))))
    assert "D4RL pen: normalized score" in stdout
    videos = list((out / "videos").rglob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)


def test_gralp_eval_on_kitchen_scores_subtasks(tmp_path):
    """The real console script with the kitchen config (from the yaml), 2 episodes, batch 2: the return of an
    episode is its number of completed subtasks, and d4rl_score.json scores it as 100 * subtasks / 4."""
    out = tmp_path / "eval"
    stdout, info, score, returns = _gralp_eval_untrained("kitchen.yaml", out, episode_length=6, size=32)
    assert len(returns) == 2 and all(r == int(r) and 0 <= r <= 4 for r in returns)  # subtasks, counted once each
    assert (score["env"], score["suite"], score["n_episodes"]) == ("kitchen", "kitchen", 2)
    assert [e["return"] for e in score["per_episode"]] == returns
    assert [e["subtasks_completed"] for e in score["per_episode"]] == [int(r) for r in returns]
    assert [e["success"] for e in score["per_episode"]] == info["per_task"][0]["metrics"]["successes"]
    assert [e["normalized_score"] for e in score["per_episode"]] == pytest.approx([25.0 * r for r in returns])
    assert score["mean_subtasks_completed"] == pytest.approx(float(np.mean(returns)))
    assert score["normalized_score"] == pytest.approx(25.0 * float(np.mean(returns)))
    assert scores.summary_line(score) in stdout
    assert "D4RL kitchen: normalized score" in stdout and "/ 4 subtasks" in stdout
    assert len(list((out / "videos").rglob("*.mp4"))) == 2


@pytest.mark.slow
def test_async_vector_env_matches_sync():
    from lerobot.envs.factory import make_env

    cfg = AdroitEnvConfig(task="door", render_width=32, render_height=32)
    sync = make_env(cfg, n_envs=2, use_async_envs=False)["adroit"][0]
    asyn = make_env(cfg, n_envs=2, use_async_envs=True)["adroit"][0]
    assert isinstance(asyn, gym.vector.AsyncVectorEnv)
    o_s, _ = sync.reset(seed=[3, 4])
    o_a, _ = asyn.reset(seed=[3, 4])
    np.testing.assert_array_equal(o_s["agent_pos"], o_a["agent_pos"])
    a = np.random.default_rng(0).uniform(-1, 1, (2, 28)).astype(np.float32)
    step_s, step_a = sync.step(a), asyn.step(a)
    np.testing.assert_array_equal(step_s[0]["agent_pos"], step_a[0]["agent_pos"])
    np.testing.assert_array_equal(step_s[1], step_a[1])
    assert len(asyn.call("render")) == 2
    assert asyn.call("_max_episode_steps") == (200, 200) and asyn.call("task_description")[0] == "open the door"
    sync.close()
    asyn.close()


@pytest.mark.slow
def test_train_on_converted_pen_then_gralp_eval(fx, tmp_path):
    """Converted D4RL pen data -> lerobot-train --policy.type=gralp (both stages, tiny) -> gralp-eval with the
    checkpoint: the policy trained on converted frames runs in the env with no remapping."""
    from lerobot_gralp.data import d4rl as d4rl_conv

    data = tmp_path / "pen"
    d4rl_conv.convert(fx / "d4rl" / "pen.hdf5", "pen", repo_id="local/pen", root=data)
    small = ["--policy.horizon=4", "--policy.planner_context=2", "--policy.latent_dim=4",
             "--policy.encoder_hidden_dim=32", "--policy.prior_hidden_dim=32", "--policy.decoder_hidden_dim=64",
             "--policy.film_embed_dim=32", "--policy.critic_hidden_dim=32", "--policy.planner_layers=2",
             "--policy.planner_heads=2", "--policy.planner_dim=32", "--policy.num_train_timesteps=20",
             "--policy.num_inference_steps=4", "--policy.cem_population=16"]
    train = [str(BIN / "lerobot-train"), "--dataset.repo_id=local/pen", f"--dataset.root={data}",
             "--policy.type=gralp", "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
             "--steps=6", "--batch_size=8", "--num_workers=0", "--save_freq=6", f"--output_dir={tmp_path / 'train'}",
             "--policy.stage1_steps=3", "--policy.stage2_steps=3", *small]
    proc = subprocess.run(train, env=subprocess_env(), capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "eval"
    cmd = [str(BIN / "gralp-eval"), f"--policy.path={ckpt}", "--env.type=adroit", "--env.task=pen",
           "--env.episode_length=10", "--env.render_width=48", "--env.render_height=48", "--eval.n_episodes=2",
           "--eval.batch_size=2", "--eval.use_async_envs=false", "--seed=0", f"--output_dir={out}"]
    proc = subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    score = json.loads((out / "d4rl_score.json").read_text())
    assert score["n_episodes"] == 2 and np.isfinite(score["normalized_score"])
    assert len(list((out / "videos").rglob("*.mp4"))) == 2
