"""D4RL hdf5 and Minari converters: round trips against fixtures from real gymnasium-robotics rollouts,
episode boundaries, metadata, every bad-input class, the kill-mid-write case, and GRALP-style batches."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import REPO_ROOT, entries, kill_while_writing, last_line, subprocess_env

from lerobot_gralp.data import d4rl as d4rl_conv
from lerobot_gralp.data import minari as minari_conv
from lerobot_gralp.data.layout import KITCHEN_TASK_TEXT
from lerobot_gralp.data.writer import DataError, read_gralp_meta
from lerobot_gralp.envs.d4rl_specs import TASKS

BIN = Path(sys.executable).parent


@pytest.fixture(scope="session")
def manifest(fx) -> dict:
    return json.loads((fx / "manifest.json").read_text())


def minari_dir(fx: Path, env: str) -> Path:
    return fx / "minari" / "gralp-test" / env / "random-v0"


def load(root: Path, repo_id: str = "local/test", **kwargs):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, **kwargs)


def column(ds, key: str) -> np.ndarray:
    return np.asarray(ds.hf_dataset.with_format("numpy")[key])


def episode_lengths(ds) -> list[int]:
    return [int(x) for x in ds.meta.episodes["length"]]


def h5_arrays(path: Path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def rewrite(src: Path, dst: Path, **changes) -> Path:
    """Copy a D4RL file, replacing (array) or deleting (None) top-level datasets."""
    arrays = h5_arrays(src)
    with h5py.File(dst, "w") as f:
        for k, v in arrays.items():
            if k in changes:
                continue
            f.create_dataset(k, data=v)
        for k, v in changes.items():
            if v is not None:
                f.create_dataset(k, data=v)
    return dst


# ----------------------------------------------------------------------------------------------
# D4RL hdf5 round trips
# ----------------------------------------------------------------------------------------------
def test_pen_round_trip(fx, manifest, tmp_path):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    summary = d4rl_conv.convert(fx / "d4rl" / "pen.hdf5", "pen", repo_id="local/pen", root=tmp_path / "pen")
    assert (summary.episodes, summary.frames, summary.fps) == (3, len(src["observations"]), 100)
    ds = load(tmp_path / "pen", "local/pen")
    assert ds.fps == TASKS["pen"].fps == 100
    assert set(ds.meta.features) >= {"observation.state", "action", "next.reward", "next.done"}
    assert "next.success" not in ds.meta.features  # D4RL's Adroit files do not record goal_achieved
    assert tuple(ds.meta.features["observation.state"]["shape"]) == (45,)
    np.testing.assert_array_equal(column(ds, "observation.state"), src["observations"].astype(np.float32))
    np.testing.assert_array_equal(column(ds, "action"), src["actions"])
    np.testing.assert_array_equal(column(ds, "next.reward").reshape(-1), src["rewards"])
    # episode boundaries on terminals / timeouts: 20-step time-out, the pen drop, 15-step time-out
    assert episode_lengths(ds) == manifest["d4rl"]["pen"]["lengths"]
    ends = np.flatnonzero(src["terminals"] | src["timeouts"])
    assert episode_lengths(ds) == list(np.diff(np.concatenate([[-1], ends])))
    done = column(ds, "next.done").reshape(-1)
    assert np.flatnonzero(done).tolist() == np.flatnonzero(src["terminals"]).tolist()
    assert manifest["d4rl"]["pen"]["terminated"] == [False, True, False]
    assert set(column(ds, "task_index").tolist()) == {0}
    meta = read_gralp_meta(tmp_path / "pen")
    assert (meta["env"], meta["gym_id"], meta["fps"]) == ("pen", "AdroitHandPen-v1", 100)
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (96.262799, 3076.8331017826877)
    assert meta["episode_ends"] == {"terminal": 1, "timeout": 2, "unfinished_kept_as_timeout": 0}
    assert meta["source_metadata"] == {"algorithm": "random", "policy/nonlinearity": "none"}


def test_door_goal_achieved_becomes_next_success(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "door.hdf5")
    d4rl_conv.convert(fx / "d4rl" / "door.hdf5", "door", repo_id="local/door", root=tmp_path / "door")
    ds = load(tmp_path / "door", "local/door")
    assert "next.success" in ds.meta.features
    success = column(ds, "next.success").reshape(-1)
    np.testing.assert_array_equal(success, src["infos/goal_achieved"])
    assert success.any() and not success.all()  # the second episode starts with the door open
    assert read_gralp_meta(tmp_path / "door")["has_success"] is True


def test_kitchen_60_dim_round_trip(fx, manifest, tmp_path):
    src = h5_arrays(fx / "d4rl" / "kitchen.hdf5")
    assert src["observations"].shape[1] == 60 and "timeouts" not in src and src["terminals"].dtype == np.float32
    d4rl_conv.convert(fx / "d4rl" / "kitchen.hdf5", "kitchen", repo_id="local/k", root=tmp_path / "k")
    ds = load(tmp_path / "k", "local/k")
    assert ds.fps == 12
    np.testing.assert_array_equal(column(ds, "observation.state"), src["observations"][:, :9])
    np.testing.assert_array_equal(column(ds, "observation.environment_state"), src["observations"][:, 9:30])
    np.testing.assert_array_equal(column(ds, "next.reward").reshape(-1), src["rewards"])
    assert src["rewards"].max() == 1.0  # the microwave-open episode
    assert episode_lengths(ds) == manifest["d4rl"]["kitchen"]["lengths"]
    assert src["terminals"][[11, 21]].all()  # D4RL's generator marks both demo ends as terminals ...
    assert not column(ds, "next.done").any()  # ... but neither demo completed its 4 subtasks: time-outs
    assert read_gralp_meta(tmp_path / "k")["episode_ends"]["terminal"] == 0
    assert ds.meta.tasks.index.tolist() == [KITCHEN_TASK_TEXT]
    meta = read_gralp_meta(tmp_path / "k")
    assert meta["kitchen_tasks"] == ["microwave", "kettle", "light switch", "slide cabinet"]
    assert (meta["ref_min_score"], meta["ref_max_score"], meta["file_has_timeouts"]) == (0.0, 4.0, False)
    assert (meta["observation_noise"]["robot"], meta["observation_noise"]["object"]) == (0.1, 0.1)


def test_trailing_frames_are_kept_as_a_timeout_episode(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    timeouts = src["timeouts"].copy()
    timeouts[-1] = False  # the file now ends mid-episode, as D4RL's *-cloned files do
    path = rewrite(fx / "d4rl" / "pen.hdf5", tmp_path / "cut.hdf5", timeouts=timeouts)
    d4rl_conv.convert(path, "pen", repo_id="local/cut", root=tmp_path / "cut")
    ds = load(tmp_path / "cut", "local/cut")
    assert episode_lengths(ds) == [20, 41, 15]
    assert not column(ds, "next.done").reshape(-1)[-1]
    assert read_gralp_meta(tmp_path / "cut")["episode_ends"]["unfinished_kept_as_timeout"] == 1


def test_split_episodes_terminal_wins_and_trailing():
    term = np.array([0, 1, 0, 0, 1, 0, 0], bool)
    tout = np.array([0, 1, 0, 1, 0, 0, 0], bool)
    spans = d4rl_conv.split_episodes(term, tout)
    assert [(s.start, s.stop, s.terminal, s.unfinished) for s in spans] == [
        (0, 2, True, False), (2, 4, False, False), (4, 5, True, False), (5, 7, False, True)]


@pytest.mark.parametrize("env,key,row,value,episode", [
    ("kitchen", "terminals", 5, np.nan, 0),     # NaN != 0 is True: it used to become an extra episode end
    ("kitchen", "terminals", 15, 0.5, 1),
    ("pen", "timeouts", 30, np.inf, 1),
    ("door", "infos/goal_achieved", 20, np.nan, 1),
])
def test_flags_must_be_0_or_1(fx, tmp_path, env, key, row, value, episode):
    src = h5_arrays(fx / "d4rl" / f"{env}.hdf5")
    flags = src[key].astype(np.float32)
    flags[row] = value
    path = rewrite(fx / "d4rl" / f"{env}.hdf5", tmp_path / "bad.hdf5", **{key: flags})
    msg = _convert_err(path, env, tmp_path)
    assert f"key '{key}'" in msg and f"episode {episode}" in msg and f"at row {row}" in msg and "expected 0 or 1" in msg


def test_horizon_timeouts_by_hand():
    term = np.array([0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], bool)
    # horizon 2: a time-out on every 2nd frame of a run; the count restarts after the terminal at 5, and a
    # frame that is both the 2nd of its piece and a terminal (10) stays a plain terminal
    assert np.flatnonzero(d4rl_conv.horizon_timeouts(term, 2)).tolist() == [1, 3, 7, 9]
    assert np.flatnonzero(d4rl_conv.horizon_timeouts(term, 3)).tolist() == [2, 8]
    assert not d4rl_conv.horizon_timeouts(term, 6).any()


def test_kitchen_demos_are_cut_at_the_horizon_as_d4rl_loads_them(fx, tmp_path):
    """A 600-frame kitchen demo (no timeouts in the file, as in every D4RL kitchen file) becomes episodes of
    280, 280 and 40 frames, the first two ending in time-outs (D4RL's max_episode_steps = 280)."""
    src = h5_arrays(fx / "d4rl" / "kitchen.hdf5")
    reps = int(np.ceil(600 / 12))
    long = {k: np.concatenate([src[k][:12]] * reps)[:600] for k in ("observations", "actions", "rewards")}
    terminals = np.zeros(600, np.float32)
    terminals[-1] = 1
    long["rewards"][-1] = 4.0  # the demo ends with its four subtasks complete: a terminal
    path = tmp_path / "long.hdf5"
    with h5py.File(path, "w") as f:
        for k, v in {**long, "terminals": terminals}.items():
            f.create_dataset(k, data=v)
    d4rl_conv.convert(path, "kitchen", repo_id="local/k", root=tmp_path / "k")
    ds = load(tmp_path / "k", "local/k")
    assert episode_lengths(ds) == [280, 280, 40]
    assert np.flatnonzero(column(ds, "next.done").reshape(-1)).tolist() == [599]
    meta = read_gralp_meta(tmp_path / "k")
    assert meta["split_at_horizon"] == 280 and meta["episode_ends"] == {
        "terminal": 1, "timeout": 2, "unfinished_kept_as_timeout": 0}
    d4rl_conv.convert(path, "kitchen", repo_id="local/k", root=tmp_path / "whole", split_at_horizon=False)
    assert episode_lengths(load(tmp_path / "whole", "local/k")) == [600]
    assert read_gralp_meta(tmp_path / "whole")["split_at_horizon"] is None


def test_kitchen_goal_block_that_names_no_subtask_needs_kitchen_tasks(fx, tmp_path):
    """A kitchen file whose goal block names no subtask (here zeroed in the second episode) is refused, naming
    the episode, instead of being labelled with a guessed task set; ``--kitchen-tasks`` gives the set, which
    then names the episode's task, sets its done rule (two subtasks: a final reward of 2 is a terminal) and is
    recorded in meta/gralp.json, where gralp-eval compares it with --env.task."""
    src = h5_arrays(fx / "d4rl" / "kitchen.hdf5")
    ends = np.flatnonzero(src["terminals"])
    obs, rewards = src["observations"].copy(), src["rewards"].copy()
    second = slice(ends[0] + 1, ends[1] + 1)
    obs[second, 30:] = 0.0
    rewards[second.stop - 1] = 2.0
    path = rewrite(fx / "d4rl" / "kitchen.hdf5", tmp_path / "nogoal.hdf5", observations=obs, rewards=rewards)
    with pytest.raises(DataError, match="names no D4RL kitchen subtask; pass --kitchen-tasks") as info:
        d4rl_conv.convert(path, "kitchen", repo_id="local/k", root=tmp_path / "k")
    assert "key 'observations', episode 1" in str(info.value) and "nogoal.hdf5" in str(info.value)
    assert not (tmp_path / "k").exists()
    with pytest.raises(DataError, match="unknown kitchen subtasks") as info:
        d4rl_conv.convert(path, "kitchen", repo_id="local/k", root=tmp_path / "k", kitchen_tasks=("dishwasher",))
    assert "key '--kitchen-tasks'" in str(info.value)
    d4rl_conv.convert(path, "kitchen", repo_id="local/k", root=tmp_path / "k", kitchen_tasks=("kettle", "microwave"))
    meta = read_gralp_meta(tmp_path / "k")
    four = ["microwave", "kettle", "light switch", "slide cabinet"]
    assert sorted(map(tuple, meta["kitchen_tasks"])) == [("microwave", "kettle"), tuple(four)]
    ds = load(tmp_path / "k", "local/k")
    done = column(ds, "next.done").reshape(-1)
    assert len(episode_lengths(ds)) == 2 and bool(done[ends[1]])  # 2 of its 2 subtasks: a terminal


def test_gralp_training_batch_with_horizon_deltas(fx, manifest, tmp_path):
    """A GRALP-style batch: observation window -24..8, actions -24..7, rewards 0..7 (H = 8).

    The frames are chosen, not shuffled, so the padding each window must carry is known exactly:
    the first frame of episode 0 pads everything before it, its last frame pads everything after.
    """
    d4rl_conv.convert(fx / "d4rl" / "kitchen.hdf5", "kitchen", repo_id="local/k", root=tmp_path / "k")
    fps = 12
    offsets = {
        "observation.state": range(-24, 9),
        "observation.environment_state": range(-24, 9),
        "action": range(-24, 8),
        "next.reward": range(0, 8),
    }
    delta = {key: [i / fps for i in offs] for key, offs in offsets.items()}
    ds = load(tmp_path / "k", "local/k", delta_timestamps=delta)
    first_len = manifest["d4rl"]["kitchen"]["lengths"][0]
    frames = [0, first_len - 1]  # first and last frame of episode 0
    batch = next(iter(torch.utils.data.DataLoader(torch.utils.data.Subset(ds, frames), batch_size=2)))
    assert batch["observation.state"].shape == (2, 33, 9)
    assert batch["observation.environment_state"].shape == (2, 33, 21)
    assert batch["action"].shape == (2, 32, 9)
    assert batch["next.reward"].shape[:2] == (2, 8)
    for key, offs in offsets.items():
        for row, frame in enumerate(frames):
            expected = torch.tensor([not 0 <= frame + o < first_len for o in offs])
            assert torch.equal(batch[f"{key}_is_pad"][row], expected), (key, frame)


def test_pen_batch_loads(fx, tmp_path):
    d4rl_conv.convert(fx / "d4rl" / "pen.hdf5", "pen", repo_id="local/pen", root=tmp_path / "pen")
    delta = {"observation.state": [i / 100 for i in range(-24, 9)], "action": [i / 100 for i in range(-24, 8)],
             "next.reward": [i / 100 for i in range(0, 8)]}
    ds = load(tmp_path / "pen", "local/pen", delta_timestamps=delta)
    item = ds[30]  # inside the 41-step episode
    assert item["observation.state"].shape == (33, 45) and item["action"].shape == (32, 24)
    assert not item["observation.state_is_pad"][24:].any()


# ----------------------------------------------------------------------------------------------
# Minari round trips
# ----------------------------------------------------------------------------------------------
def _minari_episodes(path: Path):
    import minari

    return list(minari.MinariDataset(path / "data").iterate_episodes())


def test_minari_pen_round_trip(fx, manifest, tmp_path):
    eps = _minari_episodes(minari_dir(fx, "pen"))
    minari_conv.convert(minari_dir(fx, "pen"), repo_id="local/mp", root=tmp_path / "mp")
    ds = load(tmp_path / "mp", "local/mp")
    assert ds.fps == 100 and episode_lengths(ds) == manifest["minari"]["lengths"]["pen"]
    np.testing.assert_array_equal(column(ds, "observation.state"),
                                  np.concatenate([e.observations[:-1] for e in eps]).astype(np.float32))
    np.testing.assert_array_equal(column(ds, "action"), np.concatenate([e.actions for e in eps]))
    np.testing.assert_allclose(column(ds, "next.reward").reshape(-1),
                               np.concatenate([e.rewards for e in eps]).astype(np.float32))
    np.testing.assert_array_equal(column(ds, "next.success").reshape(-1),
                                  np.concatenate([e.infos["success"][1:] for e in eps]))
    assert not column(ds, "next.done").any()  # both episodes were truncated, not terminated
    meta = read_gralp_meta(tmp_path / "mp")
    assert (meta["env"], meta["env_spec_id"], meta["source_reward_convention"]) == ("pen", "AdroitHandPen-v1", "d4rl")
    assert meta["minari_ref_scores"] == {"ref_min_score": 96.262799, "ref_max_score": 3076.8331017826877}


def test_minari_door_rewards_become_d4rl_rewards(fx, tmp_path):
    """gymnasium-robotics v1 door rewards, corrected from the next observation, equal D4RL's reward
    recomputed from the simulator when the same seeds and actions are replayed in the D4RL env."""
    from lerobot_gralp.envs.d4rl_envs import AdroitD4RLEnv

    eps = _minari_episodes(minari_dir(fx, "door"))
    minari_conv.convert(minari_dir(fx, "door"), repo_id="local/md", root=tmp_path / "md", source_reward="gymnasium")
    ds = load(tmp_path / "md", "local/md")
    converted = column(ds, "next.reward").reshape(-1)
    env = AdroitD4RLEnv("door", render_mode=None)
    replayed = []
    seeds = [20, 21]  # the fixture's episode seeds
    for ep, seed in zip(eps, seeds, strict=True):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(obs["agent_pos"], ep.observations[0].astype(np.float32))
        for a in ep.actions:
            replayed.append(env.step(a)[1])
    env.close()
    np.testing.assert_allclose(converted, np.asarray(replayed, np.float32), rtol=1e-5, atol=1e-5)
    raw = np.concatenate([e.rewards for e in eps])
    assert np.all(converted < raw - 1e-3)  # v1 added +0.1|palm - handle| where D4RL subtracts it
    meta = read_gralp_meta(tmp_path / "md")
    assert (meta["source_reward_convention"], meta["source_reward_from"]) == ("gymnasium", "--source-reward")


def _set_minari_metadata(d: Path, **changes) -> None:
    path = d / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    meta.update(changes)
    path.write_text(json.dumps(meta))


def test_minari_door_reward_convention_is_read_only_where_certain(fx, tmp_path):
    """A -v1 door dataset that does not pin its gymnasium-robotics release is refused without
    --source-reward (1.2.0 wrote D4RL's sign, 1.2.1+ the flipped one); a pinned release decides it."""
    d = _copy_minari(fx, tmp_path, "door")
    with pytest.raises(DataError) as info:
        minari_conv.convert(d, repo_id="local/md", root=tmp_path / "md")
    msg = str(info.value)
    assert "metadata.json" in msg and "AdroitHandDoor-v1" in msg and "--source-reward" in msg
    assert not (tmp_path / "md").exists()
    raw = np.concatenate([e.rewards for e in _minari_episodes(d)]).astype(np.float32)
    for release, convention, changed in (("1.4.2", "gymnasium", True), ("1.2.0", "d4rl", False)):
        _set_minari_metadata(d, requirements=["mujoco>=2.3", f"gymnasium-robotics=={release}"])
        root = tmp_path / f"md-{release}"
        minari_conv.convert(d, repo_id="local/md", root=root)
        meta = read_gralp_meta(root)
        assert meta["source_reward_convention"] == convention
        assert f"gymnasium-robotics=={release}" in meta["source_reward_from"]
        converted = column(load(root, "local/md"), "next.reward").reshape(-1)
        assert np.all(converted < raw - 1e-3) if changed else np.array_equal(converted, raw)


def test_minari_door_reward_convention_ignores_another_envs_version(fx, tmp_path):
    """With --env door given, the version of an env spec that is not Adroit's (here ``SomeLab/Arm-v3``) does
    not count as AdroitHandDoor-v3's: the convention still cannot be read, so --source-reward is required."""
    d = _copy_minari(fx, tmp_path, "door")
    spec = json.loads(json.loads((d / "data" / "metadata.json").read_text())["env_spec"])
    spec.update(id="SomeLab/Arm-v3")
    _set_minari_metadata(d, env_spec=json.dumps(spec))
    with pytest.raises(DataError, match="--source-reward") as info:
        minari_conv.convert(d, repo_id="local/md", root=tmp_path / "md", env="door")
    assert "SomeLab/Arm-v3" in str(info.value)
    assert not (tmp_path / "md").exists()
    minari_conv.convert(d, repo_id="local/md", root=tmp_path / "md", env="door", source_reward="d4rl")
    assert read_gralp_meta(tmp_path / "md")["source_reward_convention"] == "d4rl"


def test_minari_kitchen_dict_observations(fx, manifest, tmp_path):
    eps = _minari_episodes(minari_dir(fx, "kitchen"))
    minari_conv.convert(minari_dir(fx, "kitchen") / "data", repo_id="local/mk", root=tmp_path / "mk")
    ds = load(tmp_path / "mk", "local/mk")
    obs59 = np.concatenate([e.observations["observation"][:-1] for e in eps])
    assert obs59.shape[1] == 59
    np.testing.assert_array_equal(column(ds, "observation.state"), obs59[:, :9].astype(np.float32))
    np.testing.assert_array_equal(column(ds, "observation.environment_state"), obs59[:, 18:39].astype(np.float32))
    assert episode_lengths(ds) == manifest["minari"]["lengths"]["kitchen"]
    assert ds.fps == 12 and "next.success" not in ds.meta.features
    assert ds.meta.tasks.index.tolist() == [KITCHEN_TASK_TEXT]
    meta = read_gralp_meta(tmp_path / "mk")
    assert meta["kitchen_tasks"] == ["microwave", "kettle", "light switch", "slide cabinet"]
    spec_kwargs = json.loads(json.loads((minari_dir(fx, "kitchen") / "data" / "metadata.json").read_text())
                             ["env_spec"])["kwargs"]
    noise = (spec_kwargs.get("robot_noise_ratio", 0.01), spec_kwargs.get("object_noise_ratio", 0.0005))
    assert (meta["observation_noise"]["robot"], meta["observation_noise"]["object"]) == noise


def test_minari_env_inference():
    assert minari_conv.infer_env("AdroitHandRelocate-v1", "x")[0] == "relocate"
    assert minari_conv.infer_env("AdroitHandHammer-v2", None) == ("hammer", 2)
    assert minari_conv.infer_env("FrankaKitchen-v1", "D4RL/kitchen/mixed-v2") == ("kitchen", 1)
    assert minari_conv.infer_env(None, "D4RL/door/expert-v2") == ("door", None)
    assert minari_conv.infer_env(None, "pen-human-v1") == ("pen", None)
    assert minari_conv.infer_env("HalfCheetah-v5", "mujoco/halfcheetah/expert-v0") == ("generic", None)
    assert minari_conv.infer_env("PointMaze_MediumDense-v3", None) == ("pointmaze", 3)
    assert minari_conv.infer_env("gralp/PointMaze_Large-v0", None) == ("pointmaze", 0)
    assert minari_conv.infer_env(None, "D4RL/pointmaze/umaze-v2") == ("pointmaze", None)
    with pytest.raises(DataError, match="sparse-reward"):
        minari_conv.infer_env("AdroitHandPenSparse-v1", None)
    convention = minari_conv.source_reward_convention
    assert convention("door", 2, "auto")[0] == "d4rl"
    assert convention("pen", 1, "gymnasium")[0] == "d4rl"  # pen's reward has no flipped term
    assert convention("hammer", 1, "auto", flipped=True)[0] == "gymnasium"
    assert convention("hammer", 1, "auto", flipped=False)[0] == "d4rl"
    assert convention("relocate", 1, "d4rl")[0] == "d4rl"
    for version in (1, None):
        with pytest.raises(DataError, match="--source-reward"):
            convention("relocate", version, "auto")
    flipped = minari_conv.gymnasium_robotics_flipped
    assert flipped(["gymnasium_robotics == 1.2.3", "x"]) is True and flipped("gymnasium-robotics>=1.2.1") is True
    assert flipped(["gymnasium-robotics==1.2.0"]) is False and flipped(["gymnasium-robotics<1.2.1"]) is False
    assert flipped(["gymnasium-robotics==1.2.1"]) is True and flipped(["gymnasium-robotics>1.2.0"]) is True
    assert flipped(["gymnasium-robotics>=1.2"]) is None and flipped(["gymnasium-robotics"]) is None
    assert flipped(["mujoco>=3", "not a requirement !"]) is None and flipped(None) is None


def test_minari_env_override_is_checked_against_what_can_be_read(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "door")
    with pytest.raises(DataError, match="--env pen disagrees with the dataset's env spec 'AdroitHandDoor-v1'"):
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x", env="pen")
    spec = json.loads(json.loads((d / "data" / "metadata.json").read_text())["env_spec"])
    spec["kwargs"]["reward_type"] = "sparse"
    _set_minari_metadata(d, env_spec=json.dumps(spec))
    with pytest.raises(DataError, match="sparse-reward Adroit data"):  # --env does not skip this refusal
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x", env="door", source_reward="gymnasium")
    _set_minari_metadata(d, total_episodes="many")  # a wrong type in metadata.json is bad input, not a bug
    with pytest.raises(DataError, match="cannot read the Minari dataset"):
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x")


def test_minari_kitchen_removing_completed_tasks_takes_done_from_terminations(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "kitchen")
    _edit_minari_episode(d, 1, "rewards", lambda r: np.concatenate([r[:-1], [4.0]]))  # would be "all complete"
    spec = json.loads(json.loads((d / "data" / "metadata.json").read_text())["env_spec"])
    spec["kwargs"]["remove_task_when_completed"] = True  # the reward now counts new completions only
    _set_minari_metadata(d, env_spec=json.dumps(spec))
    minari_conv.convert(d, repo_id="local/mk", root=tmp_path / "mk")
    assert not column(load(tmp_path / "mk", "local/mk"), "next.done").any()  # no episode terminated
    assert "newly completed" in read_gralp_meta(tmp_path / "mk")["kitchen_reward"]


def test_minari_env_override_skips_inference(fx, tmp_path):
    """--env wins over an env spec read otherwise (--env used to be looked at only after the inference raised)."""
    d = _copy_minari(fx, tmp_path, "pen")
    _set_minari_metadata(d, dataset_id="gralp-test/arm/random-v0", env_spec=json.loads(
        (d / "data" / "metadata.json").read_text())["env_spec"].replace("AdroitHandPen-v1", "SomeLab/Arm-v0"))
    minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x", env="pen")
    assert read_gralp_meta(tmp_path / "x")["env"] == "pen"


def test_minari_kitchen_task_set_must_be_readable():
    from types import SimpleNamespace

    import gymnasium as gym

    box = gym.spaces.Box(-1, 1, (59,))
    unknown = SimpleNamespace(observation_space=box, env_spec=None)
    with pytest.raises(DataError, match="--kitchen-tasks"):
        minari_conv._kitchen_tasks(unknown)
    assert minari_conv._kitchen_tasks(unknown, ("kettle", "microwave")) == ("microwave", "kettle")  # D4RL order
    with pytest.raises(DataError, match="unknown kitchen subtasks"):
        minari_conv._kitchen_tasks(unknown, ("kettle", "dishwasher"))
    spec = SimpleNamespace(id="FrankaKitchen-v1", kwargs={})
    assert len(minari_conv._kitchen_tasks(SimpleNamespace(observation_space=box, env_spec=spec))) == 7  # env default
    goals = gym.spaces.Dict({"observation": box, "desired_goal": gym.spaces.Dict(
        {"light switch": gym.spaces.Box(-1, 1, (2,)), "kettle": gym.spaces.Box(-1, 1, (7,))})})
    assert minari_conv._kitchen_tasks(SimpleNamespace(observation_space=goals, env_spec=None)) == (
        "kettle", "light switch")


# ----------------------------------------------------------------------------------------------
# Bad inputs: each its own DataError naming file, key and episode
# ----------------------------------------------------------------------------------------------
def _bad_pen(fx, tmp_path, **changes) -> Path:
    return rewrite(fx / "d4rl" / "pen.hdf5", tmp_path / "bad.hdf5", **changes)


def _convert_err(path, env, tmp_path) -> str:
    with pytest.raises(DataError) as info:
        d4rl_conv.convert(path, env, repo_id="local/bad", root=tmp_path / "out")
    assert not (tmp_path / "out").exists()
    return str(info.value)


def test_missing_key(fx, tmp_path):
    msg = _convert_err(_bad_pen(fx, tmp_path, rewards=None), "pen", tmp_path)
    assert "bad.hdf5" in msg and "key 'rewards'" in msg and "missing" in msg


def test_ragged_lengths(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    msg = _convert_err(_bad_pen(fx, tmp_path, actions=src["actions"][:-3]), "pen", tmp_path)
    assert "key 'actions'" in msg and "ragged" in msg


@pytest.mark.parametrize("key,value", [("observations", np.nan), ("rewards", np.inf)])
def test_non_finite_values(fx, tmp_path, key, value):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    arr = src[key].copy()
    arr[25] = value  # row 25: frame 5 of episode 1
    msg = _convert_err(_bad_pen(fx, tmp_path, **{key: arr}), "pen", tmp_path)
    assert f"key '{key}'" in msg and "episode 1" in msg and "NaN/inf" in msg and "frame 5" in msg


def test_empty_file(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    empty = {k: src[k][:0] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    msg = _convert_err(_bad_pen(fx, tmp_path, **empty), "pen", tmp_path)
    assert "no frames" in msg and "key 'observations'" in msg


def test_wrong_action_dimension(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    msg = _convert_err(_bad_pen(fx, tmp_path, actions=src["actions"][:, :20]), "pen", tmp_path)
    assert "wrong action dimension" in msg and "key 'actions'" in msg


def test_wrong_observation_dimension(fx, tmp_path):
    msg = _convert_err(fx / "d4rl" / "pen.hdf5", "hammer", tmp_path)  # a pen file declared as hammer
    assert "key 'observations'" in msg and "(N, 46)" in msg


def test_unknown_env_name(fx, tmp_path):
    msg = _convert_err(fx / "d4rl" / "pen.hdf5", "walker2d", tmp_path)
    assert "unknown env 'walker2d'" in msg and "pen.hdf5" in msg


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_truncated_or_corrupt_hdf5(fx, tmp_path, damage):
    data = (fx / "d4rl" / "pen.hdf5").read_bytes()
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(data[: len(data) // 2] if damage == "truncate" else os.urandom(4096))
    msg = _convert_err(bad, "pen", tmp_path)
    assert "bad.hdf5" in msg and ("truncated or corrupt" in msg)


def test_minari_not_a_dataset_folder(tmp_path):
    with pytest.raises(DataError, match="not a Minari dataset folder"):
        minari_conv.convert(tmp_path, repo_id="local/x", root=tmp_path / "out")


def _copy_minari(fx, tmp_path, env) -> Path:
    dst = tmp_path / env
    shutil.copytree(minari_dir(fx, env), dst)
    return dst


def test_minari_unknown_env_is_converted_generically(fx, tmp_path):
    """An env the converter has no layout for: a Box observation becomes observation.state, rewards and success
    are kept, the keys are recorded, and the fps is the env's render_fps (HalfCheetah-v5: 20) or --fps."""
    d = _copy_minari(fx, tmp_path, "pen")
    spec = json.loads(json.loads((d / "data" / "metadata.json").read_text())["env_spec"])
    spec.update(id="HalfCheetah-v5", entry_point="gymnasium.envs.mujoco.half_cheetah_v5:HalfCheetahEnv", kwargs={})
    _set_minari_metadata(d, env_spec=json.dumps(spec), dataset_id="mujoco/halfcheetah/random-v0")
    minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    ds, src = load(tmp_path / "out", "local/x"), _minari_episodes(minari_dir(fx, "pen"))
    np.testing.assert_array_equal(column(ds, "observation.state"),
                                  np.concatenate([e.observations[:-1] for e in src]).astype(np.float32))
    np.testing.assert_array_equal(column(ds, "next.reward"),
                                  np.concatenate([e.rewards for e in src]).astype(np.float32))
    np.testing.assert_array_equal(column(ds, "next.success"), np.concatenate([e.infos["success"][1:] for e in src]))
    got = read_gralp_meta(tmp_path / "out")
    assert (ds.fps, got["env"], got["observation_keys"]["observation.state"]) == (20, "generic", [[None, [45]]])
    assert got["fps_from"] == "render_fps of HalfCheetah-v5"
    minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out25", fps=25)
    assert load(tmp_path / "out25", "local/x").fps == 25


def _edit_minari_episode(d: Path, episode: int, key: str, fn) -> None:
    with h5py.File(d / "data" / "main_data.hdf5", "a") as f:
        grp = f[f"episode_{episode}"]
        value = fn(grp[key][()])
        del grp[key]
        grp.create_dataset(key, data=value)


def test_minari_ragged_episode(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "pen")
    _edit_minari_episode(d, 1, "actions", lambda a: a[:-2])
    with pytest.raises(DataError) as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    msg = str(info.value)
    assert "main_data.hdf5" in msg and "key 'actions'" in msg and "episode 1" in msg and "ragged" in msg
    assert not (tmp_path / "out").exists()


def test_minari_nan_observation(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "pen")

    def poison(obs):
        obs = obs.copy()
        obs[3, 0] = np.nan
        return obs

    _edit_minari_episode(d, 1, "observations", poison)
    with pytest.raises(DataError) as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    msg = str(info.value)
    assert "key 'observations'" in msg and "episode 1" in msg and "NaN/inf" in msg and "step 3" in msg


def test_minari_empty_episode(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "pen")
    for key, keep in (("observations", 1), ("actions", 0), ("rewards", 0), ("terminations", 0), ("truncations", 0)):
        _edit_minari_episode(d, 1, key, lambda a, keep=keep: a[:keep])
    with pytest.raises(DataError, match="empty episode") as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    assert "episode 1" in str(info.value) and not (tmp_path / "out").exists()


def test_minari_wrong_action_dimension(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "pen")
    _edit_minari_episode(d, 0, "actions", lambda a: a[:, :20])
    with pytest.raises(DataError, match="wrong action dimension") as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    assert "key 'actions'" in str(info.value) and "episode 0" in str(info.value)


def test_minari_truncated_hdf5(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "pen")
    data_file = d / "data" / "main_data.hdf5"
    data = data_file.read_bytes()
    data_file.write_bytes(data[: len(data) // 3])
    with pytest.raises(DataError, match="truncated or corrupt") as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    assert "data" in str(info.value)


@pytest.mark.parametrize("where", ["open", "first episode", "later episode"])
def test_minari_errors_the_reader_does_not_name_are_not_bad_input(fx, tmp_path, monkeypatch, where):
    """Only the errors a truncated or unreadable file raises (h5py's OSError, a missing array's KeyError) read
    as bad data; anything else from minari or from our code is a bug and propagates as itself."""
    import minari

    d = _copy_minari(fx, tmp_path, "pen")

    def boom(*args, **kwargs):
        raise RuntimeError("a bug, not bad data")

    if where == "open":
        monkeypatch.setattr(minari, "MinariDataset", boom)
    else:
        real = minari.MinariDataset.iterate_episodes
        calls = []

        def failing():  # raises on the first next(), where the converter reads an episode
            boom()
            yield

        def iterate(self, *args, **kwargs):
            calls.append(args)
            if where == "first episode" or len(calls) > 1:
                return failing()
            return real(self, *args, **kwargs)

        monkeypatch.setattr(minari.MinariDataset, "iterate_episodes", iterate)
    with pytest.raises(RuntimeError, match="a bug, not bad data"):
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------
# The console script
# ----------------------------------------------------------------------------------------------
def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "gralp-convert"), *args], env=subprocess_env(), capture_output=True,
                          text=True, timeout=300, cwd=REPO_ROOT)


def test_cli_convert_summary_errors_and_overwrite(fx, tmp_path):
    out = tmp_path / "pen"
    ok = _cli("d4rl", str(fx / "d4rl" / "pen.hdf5"), "--env", "pen", "--repo-id", "local/pen", "--root", str(out))
    assert ok.returncode == 0, ok.stderr
    assert "wrote 3 episodes, 76 frames at 100 fps" in ok.stdout
    again = _cli("d4rl", str(fx / "d4rl" / "pen.hdf5"), "--env", "pen", "--repo-id", "local/pen", "--root", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr
    bad = _cli("d4rl", str(fx / "d4rl" / "pen.hdf5"), "--env", "antmaze", "--repo-id", "local/x",
               "--root", str(tmp_path / "x"))
    assert bad.returncode == 2 and "unknown env 'antmaze'" in bad.stderr and not (tmp_path / "x").exists()
    m = _cli("minari", str(minari_dir(fx, "kitchen")), "--repo-id", "local/mk", "--root", str(tmp_path / "mk"))
    assert m.returncode == 0, m.stderr
    assert "at 12 fps" in m.stdout and "observation.environment_state" in m.stdout


def test_cli_d4rl_bad_input_exits_2_naming_file_key_and_episode(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "kitchen.hdf5")
    terminals = src["terminals"].copy()
    terminals[15] = np.nan
    path = rewrite(fx / "d4rl" / "kitchen.hdf5", tmp_path / "nan.hdf5", terminals=terminals)
    proc = _cli("d4rl", str(path), "--env", "kitchen", "--repo-id", "local/k", "--root", str(tmp_path / "k"))
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert last_line(proc).startswith("gralp-convert: error: file") and "nan.hdf5" in last_line(proc)
    assert "key 'terminals'" in last_line(proc) and "episode 1" in last_line(proc) and not (tmp_path / "k").exists()


def test_cli_collect_bad_arguments_exit_2(tmp_path):
    proc = subprocess.run([str(BIN / "gralp-collect"), "robosuite", "--task", "Lift", "--episodes", "0",
                           "--repo-id", "local/x", "--root", str(tmp_path / "x")], env=subprocess_env(),
                          capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert proc.returncode == 2 and last_line(proc) == "gralp-collect: error: --episodes must be >= 1, got 0"


def test_kill_mid_write_leaves_nothing_at_root(fx, tmp_path):
    src = h5_arrays(fx / "d4rl" / "pen.hdf5")
    big = tmp_path / "big.hdf5"
    with h5py.File(big, "w") as f:  # 40 copies of the fixture's episodes: about 10 s of writing
        for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
            f.create_dataset(k, data=np.concatenate([src[k]] * 40))
    root = tmp_path / "out" / "big"
    proc = subprocess.Popen([str(BIN / "gralp-convert"), "d4rl", str(big), "--env", "pen", "--repo-id", "local/big",
                             "--root", str(root)], env=subprocess_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=REPO_ROOT)
    partial = None
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        found = list((tmp_path / "out").glob(".big.partial-*")) if (tmp_path / "out").exists() else []
        if found and any(p.is_file() for p in found[0].rglob("*.parquet")):
            partial = found[0]
            break
        time.sleep(0.1)
    assert partial is not None, "the converter never started writing"
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not root.exists()


def _big_minari(fx, tmp_path, copies: int) -> Path:
    """The pen Minari fixture with its episodes repeated ``copies`` times (metadata counts updated)."""
    d = _copy_minari(fx, tmp_path, "pen")
    with h5py.File(d / "data" / "main_data.hdf5", "a") as f:
        names = sorted(f, key=lambda n: int(n.split("_")[1]))
        for c in range(1, copies):
            for i, name in enumerate(names):
                new = c * len(names) + i
                f.copy(f[name], f, name=f"episode_{new}")
                f[f"episode_{new}"].attrs["id"] = new
        steps = sum(int(f[n].attrs["total_steps"]) for n in f)
        episodes = len(f)
    _set_minari_metadata(d, total_episodes=episodes, total_steps=steps)
    return d


def test_minari_cli_bad_input_exits_2_naming_file_key_and_episode(fx, tmp_path):
    d = _copy_minari(fx, tmp_path, "pen")
    _edit_minari_episode(d, 1, "actions", lambda a: a[:-2])
    proc = _cli("minari", str(d), "--repo-id", "local/x", "--root", str(tmp_path / "out"))
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "gralp-convert: error: file" in proc.stderr and "main_data.hdf5" in proc.stderr
    assert "key 'actions'" in proc.stderr and "episode 1" in proc.stderr
    assert last_line(proc).startswith("gralp-convert: error:")
    door = _cli("minari", str(minari_dir(fx, "door")), "--repo-id", "local/x", "--root", str(tmp_path / "door"))
    assert door.returncode == 2 and "--source-reward" in door.stderr and not (tmp_path / "door").exists()


def test_minari_kill_mid_overwrite_keeps_the_old_dataset(fx, tmp_path):
    root = tmp_path / "out"
    minari_conv.convert(minari_dir(fx, "pen"), repo_id="local/x", root=root)
    before = episode_lengths(load(root, "local/x"))
    big = _big_minari(fx, tmp_path, copies=150)
    partial = kill_while_writing([str(BIN / "gralp-convert"), "minari", str(big), "--repo-id", "local/x",
                                  "--root", str(root), "--overwrite"], root)
    assert episode_lengths(load(root, "local/x")) == before  # the old dataset is whole
    minari_conv.convert(minari_dir(fx, "pen"), repo_id="local/x", root=root, overwrite=True)
    assert not partial.exists() and entries(tmp_path) == ["out", "pen"]


def test_kitchen_done_rule_is_the_same_for_d4rl_and_minari(fx, tmp_path):
    """next.done is True on a kitchen episode's last frame exactly when all its subtasks are complete there
    (relabelled reward = number of subtasks), in both formats; other episode ends are time-outs."""
    src = h5_arrays(fx / "d4rl" / "kitchen.hdf5")
    rewards = src["rewards"].copy()
    rewards[11] = 4.0  # the last frame of demo 0 completes all four subtasks
    path = rewrite(fx / "d4rl" / "kitchen.hdf5", tmp_path / "k4.hdf5", rewards=rewards)
    d4rl_conv.convert(path, "kitchen", repo_id="local/k", root=tmp_path / "k")
    assert np.flatnonzero(column(load(tmp_path / "k", "local/k"), "next.done").reshape(-1)).tolist() == [11]
    d = _copy_minari(fx, tmp_path, "kitchen")
    _edit_minari_episode(d, 1, "rewards", lambda r: np.concatenate([r[:-1], [4.0]]))
    minari_conv.convert(d, repo_id="local/mk", root=tmp_path / "mk")
    ds = load(tmp_path / "mk", "local/mk")
    done = column(ds, "next.done").reshape(-1)
    assert np.flatnonzero(done).tolist() == [len(done) - 1]  # the last frame of episode 1, the last episode
    assert d4rl_conv.kitchen_terminal(np.array([0, 3, 4.0]), 4)
    assert not d4rl_conv.kitchen_terminal(np.array([4, 3.0]), 4)
