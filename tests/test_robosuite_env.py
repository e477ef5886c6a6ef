"""RoboSuite as a LeRobot env (``--env.type=robosuite``): gymnasium API, layout, seeding, success, rendering,
vectorized eval through LeRobot's own evaluator, and the scripted experts run through the wrapper."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from lerobot_gralp.data.layout import ROBOSUITE_OBJECT_DIMS, ROBOSUITE_TASK_TEXT, robosuite_layout, robosuite_state
from lerobot_gralp.data.scripted import make_expert, run_episode
from lerobot_gralp.envs.robosuite import GYM_ID, RobosuiteEnvConfig
from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

TASKS = list(ROBOSUITE_OBJECT_DIMS)


@pytest.mark.parametrize(("task", "obs_type"), [("Lift", "state"), ("PickPlaceCan", "state+pixels")])
def test_gymnasium_env_checker(task, obs_type):
    env = gym.make(GYM_ID, task=task, obs_type=obs_type).unwrapped
    assert env.spec is not None and env.spec.nondeterministic is False  # so check_env tests determinism
    with pytest.warns(UserWarning, match="infinity"):  # unbounded positions: the only complaint
        check_env(env)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_spaces_config_and_dataset_features_agree(task, rs):
    from lerobot.datasets import LeRobotDataset
    from lerobot.envs.utils import env_to_policy_features

    layout = robosuite_layout(task, ("agentview",))
    env = RobosuiteGymEnv(task=task, obs_type="state+pixels")
    space = env.observation_space
    assert space["agent_pos"] == gym.spaces.Box(-np.inf, np.inf, (layout.state_dim,), np.float32)
    assert space["environment_state"].shape == (layout.environment_state_dim,)
    assert space["pixels"]["agentview"] == gym.spaces.Box(0, 255, (84, 84, 3), np.uint8)
    assert env.action_space == gym.spaces.Box(-1, 1, (7,), np.float32)
    assert env.metadata["render_fps"] == 20 and env._max_episode_steps == {"Lift": 200, "PickPlaceCan": 400}[task]
    policy = env_to_policy_features(RobosuiteEnvConfig(task=task, obs_type="state+pixels"))
    assert {k: tuple(v.shape) for k, v in policy.items()} == {
        "action": (7,), "observation.state": (9,), "observation.environment_state": (layout.environment_state_dim,),
        "observation.images.agentview": (3, 84, 84),
    }
    # the collector's dataset has exactly these policy keys and shapes
    m = rs[task]
    ds = LeRobotDataset(m["collected_repo_id"], root=rs["dir"] / m["collected"])
    for key in ("action", "observation.state", "observation.environment_state"):
        assert tuple(ds.meta.features[key]["shape"]) == tuple(policy[key].shape)
    env.close()


def test_initial_observation_matches_the_recorded_state(rs):
    """reset(seed) reproduces the collector's seeded initial state; the observation is the converter's."""
    from lerobot.datasets import LeRobotDataset

    m = rs["PickPlaceCan"]
    ds = LeRobotDataset(m["collected_repo_id"], root=rs["dir"] / m["collected"])
    starts = [int(i) for i in ds.meta.episodes["dataset_from_index"]]
    env = RobosuiteGymEnv(task="PickPlaceCan", render_mode=None)
    with h5py.File(rs["dir"] / m["demo_hdf5"], "r") as f:
        for n, (seed, start) in enumerate(zip(m["collected_seeds"], starts, strict=True), start=1):
            obs, info = env.reset(seed=seed)
            assert info == {"is_success": False}
            np.testing.assert_array_equal(env.robosuite_env.sim.get_state().flatten(), f[f"data/demo_{n}/states"][0])
            frame = ds[start]
            # the recording env was reloaded from its xml (RoboSuite's DataCollectionWrapper): 1e-7 model rounding
            np.testing.assert_allclose(obs["agent_pos"], frame["observation.state"].numpy(), atol=1e-6)
            np.testing.assert_allclose(obs["environment_state"], frame["observation.environment_state"].numpy(),
                                       atol=1e-6)
    env.close()


def test_seeding_is_reproducible_and_private():
    a, b = RobosuiteGymEnv(task="Lift", render_mode=None), RobosuiteGymEnv(task="Lift", render_mode=None)
    np.random.seed(123)
    expected_next = np.random.RandomState(123).rand(2)
    oa, _ = a.reset(seed=7)
    b.reset(seed=99)
    ob, _ = b.reset(seed=7)
    for key in oa:
        np.testing.assert_array_equal(oa[key], ob[key])
    oc, _ = a.reset(seed=8)
    assert not np.array_equal(oa["environment_state"], oc["environment_state"])
    # same-seed raw RoboSuite draws (placement + joint noise), and the caller's global RNG is untouched
    np.testing.assert_array_equal(np.random.rand(2), expected_next)
    # unseeded resets continue the seeded stream
    a.reset(seed=3)
    a1, _ = a.reset()
    b.reset(seed=3)
    b1, _ = b.reset()
    np.testing.assert_array_equal(a1["environment_state"], b1["environment_state"])
    # identical steps from identical seeds
    for env in (a, b):
        env.reset(seed=11)
    for _ in range(5):
        action = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.1, 1.0], np.float32)
        ra, rb = a.step(action), b.step(action)
        np.testing.assert_array_equal(ra[0]["agent_pos"], rb[0]["agent_pos"])
    a.close()
    b.close()


def test_success_terminates_and_horizon_truncates():
    env = RobosuiteGymEnv(task="Lift", render_mode=None)
    expert = make_expert("Lift")
    out = run_episode(env, expert, seed=0)
    assert out["terminated"] and out["successes"][-1] and not out["successes"][:-1].any()
    np.testing.assert_array_equal(out["rewards"], out["successes"].astype(np.float32))  # sparse: 1 on success
    # the cube is really up: RoboSuite's own check on the final state
    assert env.robosuite_env._check_success()
    cube_z = env.raw_observation["cube_pos"][2]
    assert cube_z > env.robosuite_env.model.mujoco_arena.table_offset[2] + 0.04
    env.close()

    short = RobosuiteGymEnv(task="Lift", render_mode=None, episode_length=5)
    short.reset(seed=0)
    flags = [short.step(np.zeros(7, np.float32))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]  # truncated, not terminated
    short.close()

    dense = RobosuiteGymEnv(task="Lift", render_mode=None, dense_reward=True)
    out = run_episode(dense, make_expert("Lift"), seed=0)
    assert out["terminated"] and out["rewards"][-1] == 1.0
    assert 0 < out["rewards"][:-1].max() < 1 and out["rewards"][0] > 0  # reaching/grasping shaping
    dense.close()


def _closing_runs(actions: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of steps whose gripper action closes."""
    closing = np.concatenate([[False], actions[:, 6] > 0, [False]])
    edges = np.flatnonzero(np.diff(closing.astype(int)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan"])
def test_early_close_misses_once_then_grasps(task):
    """``early_close=1`` (``gralp-collect --early-close 1``): the first attempt closes once the descent is within
    EARLY_CLOSE of its grasp target, on nothing (the object stays on the table), the retry goes down open past
    that height and closes at the target, and the episode still succeeds; ``early_close=0`` is the clean script
    action for action."""
    from lerobot_gralp.data.scripted import EARLY_CLOSE

    env = RobosuiteGymEnv(task=task, render_mode=None)
    obj_key = make_expert(task).OBJECT_KEY
    depth = make_expert(task).GRASP_DEPTH
    runs = {}
    for early in (1, 0):
        expert = make_expert(task, early_close=early)
        env.reset(seed=3)
        expert.reset()
        eef, obj, actions = [], [], []
        terminated = truncated = False
        while not (terminated or truncated):
            raw = env.raw_observation
            eef.append(np.array(raw["robot0_eef_pos"]))
            obj.append(np.array(raw[obj_key]))
            actions.append(expert.act(raw, env.robosuite_env))
            _, _, terminated, truncated, _ = env.step(actions[-1])
        assert terminated, f"early_close={early}: the episode must still succeed"
        runs[early] = (np.stack(eef), np.stack(obj), np.stack(actions))
    env.close()
    clean = run_episode(RobosuiteGymEnv(task=task, render_mode=None), make_expert(task), seed=3)
    np.testing.assert_array_equal(runs[0][2], clean["actions"])  # early_close=0: the clean script

    eef, obj, actions = runs[1]
    closings = _closing_runs(actions)
    assert len(closings) >= 2
    (first, first_end), (second, _) = closings[0], closings[1]
    above_target = eef[:, 2] - (obj[:, 2] + depth)  # height of the gripper above its grasp target
    # the flawed attempt: its first step within EARLY_CLOSE of the target (still open, as every last step of a
    # descent) starts the grasp, which closes from the next step on and holds the gripper there
    trigger = first - 1
    assert above_target[trigger] <= EARLY_CLOSE < above_target[trigger - 1]
    assert above_target[trigger] > EARLY_CLOSE - 0.03  # one descent step below the threshold at most
    assert np.abs(eef[first : first + 6, 2] - eef[trigger, 2]).max() < 0.01  # the grasp phase's 6 steps
    # ... on nothing: the object has not left the table when the gripper opens again
    assert obj[first_end + 5, 2] - obj[0, 2] < 0.005
    # the retry passes that height open and closes at the target, as the clean script does
    retry = np.arange(first_end, second)
    assert (above_target[retry] <= EARLY_CLOSE).any() and (actions[retry, 6] < 0).all()
    assert np.linalg.norm(eef[second] - (obj[second] + [0.0, 0.0, depth])) < 0.02
    assert np.abs(eef[second : second + 6, 2] - eef[second, 2]).max() < 0.01  # and holds there while closing
    clean_first = _closing_runs(runs[0][2])[0][0]
    assert np.linalg.norm(runs[0][0][clean_first] - (runs[0][1][clean_first] + [0.0, 0.0, depth])) < 0.02
    assert len(actions) > len(runs[0][2])  # the miss costs steps


def test_render_and_pixels():
    env = RobosuiteGymEnv(task="Lift", obs_type="state+pixels", visualization_height=64, visualization_width=96)
    obs, _ = env.reset(seed=0)
    img = obs["pixels"]["agentview"]
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8 and img.std() > 10
    frame = env.render()
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8
    # top-row-first: the sky/background is at the top, the table near the bottom differs from it
    assert not np.allclose(img[:10].mean(), img[-10:].mean(), atol=5)
    obs2, *_ = env.step(np.array([0, 0, 1, 0, 0, 0, -1], np.float32))
    assert np.abs(obs2["pixels"]["agentview"].astype(int) - img).mean() > 0.1  # the arm moved
    env.close()
    assert RobosuiteGymEnv(task="Lift", render_mode=None).render() is None


def test_lerobot_builds_the_env_from_the_registered_config():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import preprocess_observation

    import lerobot_policy_gralp  # noqa: F401  (what lerobot's plugin discovery imports)

    assert EnvConfig.get_choice_class("robosuite") is RobosuiteEnvConfig
    cfg = make_env_config("robosuite", task="PickPlaceCan", obs_type="state+pixels", episode_length=50)
    envs = make_env(cfg, n_envs=2, use_async_envs=False)
    vec = envs["PickPlaceCan"][0]
    obs, _ = vec.reset(seed=[0, 1])
    batch = preprocess_observation(obs)
    assert batch["observation.state"].shape == (2, 9) and batch["observation.environment_state"].shape == (2, 14)
    assert batch["observation.images.agentview"].shape == (2, 3, 84, 84)
    assert list(vec.call("task_description")) == [ROBOSUITE_TASK_TEXT["PickPlaceCan"]] * 2
    assert vec.call("_max_episode_steps") == (50, 50) and vec.metadata["render_fps"] == 20
    single = RobosuiteGymEnv(task="PickPlaceCan", render_mode=None)
    for i, seed in enumerate((0, 1)):  # a sub-env seeded s starts where a lone env seeded s starts
        np.testing.assert_array_equal(obs["agent_pos"][i], single.reset(seed=seed)[0]["agent_pos"])
    vec.close()
    single.close()
    with pytest.raises(ValueError, match="unknown RoboSuite task 'Door'"):
        RobosuiteEnvConfig(task="Door")


def _scripted_policy(vec, task: str):
    """A PreTrainedPolicy driving the scripted experts of a SyncVectorEnv's sub-envs (for LeRobot's evaluator)."""
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.pretrained import PreTrainedPolicy

    class ScriptedPolicy(PreTrainedPolicy):
        config_class = ACTConfig
        name = "scripted"

        def __init__(self):
            super().__init__(ACTConfig())
            self.experts = [make_expert(task) for _ in range(vec.num_envs)]
            self.checked = 0

        def get_optim_params(self):
            return {}

        def reset(self):
            for expert in self.experts:
                expert.reset()

        def forward(self, batch):
            raise NotImplementedError

        def predict_action_chunk(self, batch, **kwargs):
            return self.select_action(batch)[:, None]

        def select_action(self, batch, **kwargs):
            actions = []
            for i, expert in enumerate(self.experts):
                env = vec.envs[i].unwrapped
                # the policy batch LeRobot built is exactly the env's layout observation
                np.testing.assert_array_equal(batch["observation.state"][i].numpy(),
                                              robosuite_state(env.raw_observation))
                self.checked += 1
                actions.append(expert.act(env.raw_observation, env.robosuite_env))
            return torch.from_numpy(np.stack(actions))

    return ScriptedPolicy()


def test_lerobot_evaluator_counts_successes_with_batched_seeded_envs(tmp_path):
    """LeRobot's own eval loop (rollout/eval_policy) on batch_size 2: success detection, seeds, videos, and the
    same episodes (observations and actions per seed) as with batch_size 1."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.scripts.lerobot_eval import eval_policy

    cfg = RobosuiteEnvConfig(task="Lift")
    identity = PolicyProcessorPipeline(steps=[])
    action_identity = PolicyProcessorPipeline(steps=[], to_transition=policy_action_to_transition,
                                              to_output=transition_to_policy_action)
    results = []
    for batch_size in (2, 1):
        vec = cfg.create_envs(n_envs=batch_size)["Lift"][0]
        policy = _scripted_policy(vec, "Lift")
        render = 1 if batch_size == 2 else 0
        info = eval_policy(vec, policy, identity, identity, identity, action_identity, n_episodes=2,
                           max_episodes_rendered=render, videos_dir=tmp_path / "videos", start_seed=10,
                           return_episode_data=True)
        vec.close()
        assert policy.checked > 0
        results.append(info)
    for info in results:
        assert info["aggregated"]["pc_success"] == 100.0
        assert [e["seed"] for e in info["per_episode"]] == [10, 11]
        assert all(e["success"] and e["max_reward"] == 1.0 for e in info["per_episode"])
    videos = results[0]["video_paths"]
    assert len(videos) == 1 and Path(videos[0]).stat().st_size > 1000
    # same seeds, same episodes whatever the batch size: every observation and action of each seed's episode
    # (LeRobot's own record of the rollout, cut at the episode's end), which differ between the two seeds
    batched, single = (_episodes(info) for info in results)
    assert len(batched) == len(single) == 2
    assert batched[0]["observation.environment_state"].shape[1] == 10
    seed10, seed11 = batched
    assert not np.array_equal(seed10["action"], seed11["action"])  # different lengths or values
    assert not np.array_equal(seed10["observation.environment_state"][0], seed11["observation.environment_state"][0])
    for seed, (a, b) in zip((10, 11), zip(batched, single, strict=True), strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"seed {seed}: {key}")


def _episodes(info: dict) -> list[dict[str, np.ndarray]]:
    """The frames of each episode of ``eval_policy(..., return_episode_data=True)``, in episode order."""
    data = info["episodes"]
    index = data["episode_index"].numpy()
    keys = ["action", "observation.state", "observation.environment_state", "next.reward", "next.success"]
    return [{k: data[k].numpy()[index == ep] for k in keys} for ep in np.unique(index)]


def _expert_success(task: str, seeds, noise: float = 0.0) -> float:
    env = RobosuiteGymEnv(task=task, render_mode=None)
    expert = make_expert(task, noise=noise, rng=np.random.default_rng(0))
    wins = [run_episode(env, expert, seed=s)["terminated"] for s in seeds]
    env.close()
    return float(np.mean(wins))


@pytest.mark.parametrize(("task", "n"), [("Lift", 10), ("PickPlaceCan", 10)])
def test_scripted_experts_succeed_through_the_wrapper(task, n):
    assert _expert_success(task, range(1000, 1000 + n)) >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_scripted_experts_succeed_on_50_seeds(task):
    assert _expert_success(task, range(2000, 2050)) >= 0.9
