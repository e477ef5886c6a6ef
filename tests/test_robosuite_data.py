"""RoboSuite data: ``gralp-collect robosuite``, ``gralp-convert robosuite`` (state replay) and
``gralp-convert robomimic``, on fixtures made from real RoboSuite rollouts
(tests/fixtures/make_robosuite_fixtures.py)."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import entries, kill_while_writing, last_line, subprocess_env

from lerobot_gralp.cli import collect_main, convert_main
from lerobot_gralp.data import robomimic, robosuite_demo
from lerobot_gralp.data.layout import ROBOSUITE_TASK_TEXT, robosuite_layout
from lerobot_gralp.data.writer import DataError, check_target, read_gralp_meta

BIN = Path(sys.executable).parent
COLUMNS = ["observation.state", "observation.environment_state", "action", "next.reward", "next.done",
           "next.success", "episode_index", "frame_index"]


def load(root: Path, repo_id: str = "local/test"):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    hf = ds.hf_dataset.with_format("numpy")
    cols = {k: np.stack(hf[k]) for k in COLUMNS}
    return ds, cols


def lengths(ds) -> list[int]:
    return [int(n) for n in ds.meta.episodes["length"]]


def nothing_at(root: Path) -> bool:
    leftovers = list(root.parent.glob(f".{root.name}.partial-*"))
    return not root.exists() and not leftovers


# ----------------------------------------------------------------------------------------------
# demo.hdf5 (written through RoboSuite's DataCollectionWrapper)
# ----------------------------------------------------------------------------------------------
def test_demo_hdf5_has_robosuite_gather_layout(rs, tmp_path):
    """Our gather writes what RoboSuite's own gather_demonstrations_as_hdf5 writes from the same episode folders."""
    from robosuite.scripts.collect_human_demonstrations import gather_demonstrations_as_hdf5

    ours = rs["dir"] / "lift_demo.hdf5"
    raw = tmp_path / "raw"
    shutil.copytree(rs["dir"] / "lift_raw", raw, ignore=shutil.ignore_patterns("demos.json"))
    with h5py.File(ours, "r") as f:
        env_info = f["data"].attrs["env_info"]
    gather_demonstrations_as_hdf5(str(raw), str(tmp_path), env_info)
    with h5py.File(ours, "r") as a, h5py.File(tmp_path / "demo.hdf5", "r") as b:
        assert set(a["data"].attrs) == set(b["data"].attrs) == {"date", "time", "repository_version", "env",
                                                                   "env_info"}
        for key in ("repository_version", "env", "env_info"):
            assert a["data"].attrs[key] == b["data"].attrs[key]
        assert sorted(a["data"]) == sorted(b["data"]) == ["demo_1", "demo_2", "demo_3"]
        # RoboSuite's gather walks os.listdir order; ours keeps collection order: match demos by content
        theirs = {b["data"][d]["states"][0].tobytes(): d for d in b["data"]}
        for demo in a["data"]:
            other = b["data"][theirs[a["data"][demo]["states"][0].tobytes()]]
            assert set(a["data"][demo]) == set(other) == {"states", "actions"}
            assert a["data"][demo].attrs["model_file"] == other.attrs["model_file"]
            for key in ("states", "actions"):
                x, y = a["data"][demo][key], other[key]
                assert x.dtype == y.dtype and x.shape == y.shape
                np.testing.assert_array_equal(x[()], y[()])
    mapping = json.loads((rs["dir"] / "lift_raw" / "demos.json").read_text())
    assert list(mapping) == ["demo_1", "demo_2", "demo_3"]


@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan"])
def test_replay_converter_regenerates_the_collected_dataset_exactly(rs, tmp_path, task, capsys):
    m = rs[task]
    root = tmp_path / "converted"
    code = convert_main(["robosuite", str(rs["dir"] / m["demo_hdf5"]), "--repo-id", "local/test",
                         "--root", str(root)])
    out = capsys.readouterr().out
    assert code == 0
    assert "max |replayed - stored state| = 0 " in out and out.strip().splitlines()[-1].startswith("wrote ")
    converted, a = load(root)
    collected, b = load(rs["dir"] / m["collected"], m["collected_repo_id"])
    assert converted.fps == collected.fps == 20
    assert lengths(converted) == lengths(collected) and len(lengths(converted)) == len(m["collected_seeds"])
    for key in COLUMNS:  # live-env observations == observations regenerated from the stored states
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    expected = robosuite_layout(task).features()
    for key, ft in expected.items():
        assert tuple(converted.meta.features[key]["shape"]) == tuple(ft["shape"]) and \
            converted.meta.features[key]["dtype"] == ft["dtype"]
    # actions are the hdf5's, frame by frame; every demo ends at its (first) success
    with h5py.File(rs["dir"] / m["demo_hdf5"], "r") as f:
        actions = np.concatenate([f["data"][f"demo_{i}"]["actions"][()] for i in range(1, len(f["data"]) + 1)])
    np.testing.assert_array_equal(a["action"], actions.astype(np.float32))
    ends = np.cumsum(lengths(converted)) - 1
    assert a["next.done"][ends].all() and a["next.done"].sum() == len(ends)
    assert a["next.success"][ends].all() and a["next.success"].sum() == len(ends)
    np.testing.assert_array_equal(a["next.reward"], a["next.success"].astype(np.float32))  # sparse
    meta = read_gralp_meta(root)
    assert meta["replay"]["max_deviation"] == 0.0 and meta["task"] == task
    # what gralp-eval compares with the eval env: the recording's arm controller and rate (the collector's:
    # RoboSuite 1.5's OSC_POSE at 20 Hz)
    assert meta["eval_env_mismatch"] == {} and meta["control_freq"] == 20
    assert meta["arm_controller"]["type"] == "OSC_POSE" and meta["arm_controller"]["kp"] == 150
    tasks = converted.meta.tasks
    assert list(tasks.index) == [ROBOSUITE_TASK_TEXT[task]]


def _demo_from_robomimic(src: Path, dst: Path, env_info: str) -> None:
    """A RoboSuite demo.hdf5 holding the robomimic fixture's states/actions (they run past the success)."""
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        data = g.create_group("data")
        data.attrs.update(env=json.loads(f["data"].attrs["env_args"])["env_name"], env_info=env_info,
                          repository_version="1.5.1", date="1-1-2026", time="0:0:0")
        for i, demo in enumerate(sorted(f["data"], key=lambda n: int(n[5:])), start=1):
            grp = data.create_group(f"demo_{i}")
            grp.attrs["model_file"] = f["data"][demo].attrs["model_file"]
            grp.create_dataset("states", data=f["data"][demo]["states"][()])
            grp.create_dataset("actions", data=f["data"][demo]["actions"][()])


def test_replay_converter_ends_episodes_at_first_success_and_matches_robomimic_obs(rs, tmp_path):
    m = rs["Lift"]
    with h5py.File(rs["dir"] / m["demo_hdf5"], "r") as f:
        env_info = f["data"].attrs["env_info"]
    src = tmp_path / "demo.hdf5"
    _demo_from_robomimic(rs["dir"] / m["robomimic_hdf5"], src, env_info)
    cut = robosuite_demo.convert(src, repo_id="local/test", root=tmp_path / "cut")
    full = robosuite_demo.convert(src, repo_id="local/test", root=tmp_path / "full", keep_after_success=True)
    assert cut.frames == sum(s + 1 for s in m["robomimic_first_success"])
    assert full.frames == sum(m["robomimic_lengths"])
    ds_cut, a = load(tmp_path / "cut")
    ds_full, b = load(tmp_path / "full")
    assert lengths(ds_cut) == [s + 1 for s in m["robomimic_first_success"]]
    assert lengths(ds_full) == m["robomimic_lengths"]
    ends = np.cumsum(lengths(ds_cut)) - 1
    assert a["next.done"][ends].all() and a["next.done"].sum() == len(ends)
    with h5py.File(rs["dir"] / m["robomimic_hdf5"], "r") as f:
        demos = [f["data"][f"demo_{i}"] for i in range(len(f["data"]))]
        state = np.concatenate([np.concatenate([d["obs"][k][()] for k in
                                                ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")], 1)
                                for d in demos])
        obj = np.concatenate([d["obs"]["object"][()] for d in demos])
        success = np.concatenate([d["dones"][()] for d in demos]).astype(bool)
    # the same states give the same observations as the live env recorded (RoboSuite's cache semantics too)
    np.testing.assert_array_equal(b["observation.state"], state.astype(np.float32))
    np.testing.assert_array_equal(b["observation.environment_state"], obj.astype(np.float32))
    np.testing.assert_array_equal(b["next.success"], success)
    # with frames after success kept, the episode is still terminal (it ends in a success state)
    assert b["next.done"][np.cumsum(lengths(ds_full)) - 1].all()


def _edited(src: Path, dst: Path, edit) -> Path:
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


def test_replay_check_names_the_demo_and_step_that_does_not_reproduce(rs, tmp_path, caplog):
    m = rs["Lift"]

    def tamper(f):
        f["data/demo_2/actions"][10] = f["data/demo_2/actions"][10] + np.array([0.8, 0, 0, 0, 0, 0, 0])

    src = _edited(rs["dir"] / m["demo_hdf5"], tmp_path / "tampered.hdf5", tamper)
    root = tmp_path / "out"
    with pytest.raises(DataError, match=r"demo_2.*action 10 .*states\[11\]") as err:
        robosuite_demo.convert(src, repo_id="local/test", root=root)
    assert "tampered.hdf5" in str(err.value) and "data/demo_2/states" in str(err.value)
    assert nothing_at(root)
    with caplog.at_level(logging.WARNING):
        summary = robosuite_demo.convert(src, repo_id="local/test", root=root, on_mismatch="warn")
    assert summary.episodes == 3 and "demo demo_2" in caplog.text and "action 10" in caplog.text
    reports = {r.demo: r for r in summary.extra["replay"]}
    assert reports["demo_1"].max_deviation == 0 and reports["demo_3"].max_deviation == 0
    assert reports["demo_2"].max_deviation > 1e-3 and reports["demo_2"].worst_step == 10


# ----------------------------------------------------------------------------------------------
# robomimic
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan"])
def test_robomimic_round_trip(rs, tmp_path, task):
    m = rs[task]
    src = rs["dir"] / m["robomimic_hdf5"]
    summary = robomimic.convert(src, repo_id="local/test", root=tmp_path / "all", keep_after_success=True)
    ds, a = load(tmp_path / "all")
    assert ds.fps == 20 and lengths(ds) == m["robomimic_lengths"] and summary.frames == sum(m["robomimic_lengths"])
    with h5py.File(src, "r") as f:
        demos = [f["data"][f"demo_{i}"] for i in range(len(m["robomimic_lengths"]))]
        for key, parts in {
            "observation.state": [np.concatenate([d["obs"][k][()] for k in
                                                  ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")], 1)
                                  for d in demos],
            "observation.environment_state": [d["obs"]["object"][()] for d in demos],
            "action": [d["actions"][()] for d in demos],
            "next.reward": [d["rewards"][()] for d in demos],
            "next.success": [d["dones"][()] for d in demos],  # done_mode 0 = success states
        }.items():
            np.testing.assert_array_equal(a[key], np.concatenate(parts).astype(a[key].dtype), err_msg=key)
    np.testing.assert_array_equal(a["episode_index"], np.repeat(np.arange(len(demos)), m["robomimic_lengths"]))
    # default: each episode ends at its first success
    ds_cut, b = load(Path(robomimic.convert(src, repo_id="local/test", root=tmp_path / "cut").root))
    assert lengths(ds_cut) == [s + 1 for s in m["robomimic_first_success"]]
    ends = np.cumsum(lengths(ds_cut)) - 1
    assert b["next.done"][ends].all() and b["next.done"].sum() == len(ends) and b["next.success"].sum() == len(ends)
    assert set(ds_cut.meta.features) >= set(robosuite_layout(task).features())


def test_robomimic_filter_keys_and_int_demo_order(rs, tmp_path):
    m = rs["Lift"]
    src = rs["dir"] / m["robomimic_hdf5"]
    train = robomimic.convert(src, repo_id="local/test", root=tmp_path / "train", filter_key="train")
    valid = robomimic.convert(src, repo_id="local/test", root=tmp_path / "valid", filter_key="valid")
    first = m["robomimic_first_success"]
    assert (train.episodes, train.frames) == (2, first[0] + first[1] + 2)
    assert (valid.episodes, valid.frames) == (1, first[2] + 1)

    def renumber(f):  # demo_0, demo_1, demo_2 -> demo_10, demo_2, demo_9: int order is 2, 9, 10
        for old, new in (("demo_0", "demo_10"), ("demo_1", "demo_2x"), ("demo_2", "demo_9"), ("demo_2x", "demo_2")):
            f["data"].move(old, new)

    shuffled = _edited(src, tmp_path / "renumbered.hdf5", renumber)
    out = robomimic.convert(shuffled, repo_id="local/test", root=tmp_path / "order", keep_after_success=True)
    assert read_gralp_meta(out.root)["demos"] == ["demo_2", "demo_9", "demo_10"]
    ds, _ = load(out.root)
    lens = m["robomimic_lengths"]
    assert lengths(ds) == [lens[1], lens[2], lens[0]]


# ----------------------------------------------------------------------------------------------
# bad input: each class its own DataError naming file, key and episode; nothing written
# ----------------------------------------------------------------------------------------------
def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


DEMO_DEFECTS = {
    "missing key": (lambda f: f["data/demo_2"].__delitem__("actions"), "data/demo_2/actions", "demo_2",
                    "missing required key"),
    "missing model_file": (lambda f: f["data/demo_3"].attrs.__delitem__("model_file"), "model_file", "demo_3",
                           "missing required attribute"),
    "ragged": (lambda f: _replace(f, "data/demo_1/actions", f["data/demo_1/actions"][:-3]), "data/demo_1/actions",
               "demo_1", "ragged"),
    "nan": (lambda f: _set(f, "data/demo_2/states", 5, np.nan), "data/demo_2/states", "demo_2", "NaN/inf"),
    "inf": (lambda f: _set(f, "data/demo_3/actions", 7, np.inf), "data/demo_3/actions", "demo_3", "NaN/inf"),
    "empty": (lambda f: (_replace(f, "data/demo_2/states", f["data/demo_2/states"][:0]),
                         _replace(f, "data/demo_2/actions", f["data/demo_2/actions"][:0])),
              "data/demo_2/states", "demo_2", "empty"),
    "action dim": (lambda f: _replace(f, "data/demo_1/actions", f["data/demo_1/actions"][:, :6]),
                   "data/demo_1/actions", "demo_1", "expected 7 values per frame"),
    "unknown env": (lambda f: f["data"].attrs.__setitem__("env", "Door"), "data.attrs['env']", None,
                    "unknown env 'Door'"),
    "state dim": (lambda f: _replace(f, "data/demo_1/states", f["data/demo_1/states"][:, :-1]), "data/demo_1/states",
                  "demo_1", "values per frame but"),
}


def _replace(f, key, value):
    del f[key]
    f[key] = value


def _set(f, key, row, value):
    arr = f[key][()]
    arr[row, 0] = value
    f[key][...] = arr


@pytest.mark.parametrize("defect", list(DEMO_DEFECTS))
def test_demo_converter_rejects_bad_input(rs, tmp_path, defect):
    edit, key, episode, message = DEMO_DEFECTS[defect]
    src = _edited(rs["dir"] / rs["Lift"]["demo_hdf5"], tmp_path / "bad.hdf5", edit)
    root = tmp_path / "out"
    with pytest.raises(DataError) as err:
        robosuite_demo.convert(src, repo_id="local/test", root=root)
    text = str(err.value)
    assert "bad.hdf5" in text and key in text and message in text, text
    if episode:
        assert f"episode {episode}" in text, text
    assert nothing_at(root)


def _rm_set(f, demo, key, row, value):
    _set(f, f"data/{demo}/obs/{key}", row, value)


ROBOMIMIC_DEFECTS = {
    "missing obs key": (lambda f: f["data/demo_1/obs"].__delitem__("object"), "data/demo_1/obs/object", "demo_1",
                        "missing required key"),
    "ragged": (lambda f: _replace(f, "data/demo_2/rewards", f["data/demo_2/rewards"][:-1]), "data/demo_2", "demo_2",
               "ragged"),
    "nan": (lambda f: _rm_set(f, "demo_0", "robot0_eef_pos", 3, np.nan), "data/demo_0/obs/robot0_eef_pos", "demo_0",
            "NaN/inf"),
    "empty": (lambda f: [_replace(f, f"data/demo_1/{k}", f[f"data/demo_1/{k}"][:0]) for k in
                         ["actions", "rewards", "dones"] + [f"obs/{o}" for o in list(f["data/demo_1/obs"])]],
              "data/demo_1/actions", "demo_1", "empty"),
    "action dim": (lambda f: _replace(f, "data/demo_2/actions", np.zeros((len(f["data/demo_2/actions"]), 8))),
                   "data/demo_2/actions", "demo_2", "expected 7 values per frame"),
    "object dim": (lambda f: _replace(f, "data/demo_0/obs/object", f["data/demo_0/obs/object"][:, :9]),
                   "data/demo_0/obs/object", "demo_0", "expected 10 values per frame"),
    "unknown env": (lambda f: f["data"].attrs.__setitem__(
        "env_args", json.dumps({**json.loads(f["data"].attrs["env_args"]), "env_name": "Door"})),
        "data.attrs['env_args']", None, "unknown env 'Door'"),
    "bad demo name": (lambda f: f["data"].move("demo_1", "trajectory"), "data", None, "expected demo_<int>"),
}


@pytest.mark.parametrize("defect", list(ROBOMIMIC_DEFECTS))
def test_robomimic_converter_rejects_bad_input(rs, tmp_path, defect):
    edit, key, episode, message = ROBOMIMIC_DEFECTS[defect]
    src = _edited(rs["dir"] / rs["Lift"]["robomimic_hdf5"], tmp_path / "bad.hdf5", edit)
    root = tmp_path / "out"
    with pytest.raises(DataError) as err:
        robomimic.convert(src, repo_id="local/test", root=root)
    text = str(err.value)
    assert "bad.hdf5" in text and key in text and message in text, text
    if episode:
        assert f"episode {episode}" in text, text
    assert nothing_at(root)


def test_robomimic_controller_and_rate_are_compared_with_the_eval_env(rs, tmp_path, caplog):
    src = rs["dir"] / rs["Lift"]["robomimic_hdf5"]
    robomimic.convert(src, repo_id="local/test", root=tmp_path / "same")
    assert read_gralp_meta(tmp_path / "same")["eval_env_mismatch"] == {}

    def old_style(f):  # robomimic's RoboSuite 1.2 layout: a flat OSC_POSE config with control_delta, 10 Hz, kp 100
        args = json.loads(f["data"].attrs["env_args"])
        arm = dict(args["env_kwargs"]["controller_configs"]["body_parts"]["right"], kp=100, control_delta=True)
        arm.pop("input_type")
        args["env_kwargs"].update(controller_configs=arm, control_freq=10)
        f["data"].attrs["env_args"] = json.dumps(args)

    other = _edited(src, tmp_path / "other.hdf5", old_style)
    with caplog.at_level(logging.WARNING):
        robomimic.convert(other, repo_id="local/test", root=tmp_path / "other")
    meta = read_gralp_meta(tmp_path / "other")
    assert meta["eval_env_mismatch"] == {"control_freq": [10, 20], "controller.kp": [100, 150]}
    assert meta["control_freq"] == 10 and meta["arm_controller"]["kp"] == 100  # for gralp-eval's check
    assert meta["robot"] == "Panda" and meta["task"] == "Lift"
    assert meta["arm_controller"]["input_type"] == "delta"  # control_delta read as input_type
    text = caplog.text
    assert "other.hdf5" in text and "control_freq is 10" in text and "--env.fps=10" in text and "kp is 100" in text


def test_eval_env_first_frame_has_the_current_relative_pose_and_nothing_else_changes():
    """RoboSuite's Can_to_robot0_eef_* read the can pose from the observation cache before refreshing it: zero on
    an episode's first frame in RoboSuite's own env. The eval env reads frame 0 twice (the cache filled from the
    frame itself), so those dims are the can's current pose in the gripper frame; every other observation, and
    every Lift observation, is what a single read gives."""
    from lerobot_gralp.data.layout import ROBOSUITE_CACHED_OBJECT_DIMS
    from lerobot_gralp.data.robomimic import object_in_gripper
    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

    for task, cached in (("Lift", set()), ("PickPlaceCan", {"Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat",
                                                            "object-state"})):
        env = RobosuiteGymEnv(task=task, episode_length=5, obs_type="state", render_mode=None)
        obs, _ = env.reset(seed=3)
        raw = env.raw_observation
        base = env.robosuite_env
        saved, base._obs_cache = base._obs_cache, {}
        single = dict(base._get_observations(force_update=True))  # one read from an empty cache
        base._obs_cache = saved
        assert set(single) == set(raw)
        for key in set(raw) - cached:
            np.testing.assert_array_equal(raw[key], single[key], err_msg=f"{task} {key}")
        if task == "PickPlaceCan":
            dims = ROBOSUITE_CACHED_OBJECT_DIMS[task]
            assert not single["object-state"][dims].any()  # RoboSuite's own frame 0
            expected = object_in_gripper(raw["Can_pos"], raw["Can_quat"], raw["robot0_eef_pos"], raw["robot0_eef_quat"])
            np.testing.assert_allclose(obs["environment_state"][dims], expected, atol=1e-6)
            assert np.abs(expected[:3]).max() > 0.05  # the can is not at the gripper
            np.testing.assert_array_equal(raw["object-state"][7:], single["object-state"][7:])
            env.step(np.zeros(7))
            raw = env.raw_observation  # later frames: the dims are RoboSuite's cached relative features
            np.testing.assert_array_equal(raw["object-state"][dims],
                                          np.concatenate([raw["Can_to_robot0_eef_pos"], raw["Can_to_robot0_eef_quat"]]))
        env.close()


def test_robomimic_can_first_frame_matches_the_eval_env_after_reset(rs, tmp_path):
    """robomimic's dataset_states_to_obs leaves Can_to_robot0_eef_* of frame 0 from the cache of another
    state; the eval env emits the can's current pose in the gripper frame there after reset. The converter writes
    the eval env's frame 0."""
    from lerobot_gralp.data.layout import ROBOSUITE_CACHED_OBJECT_DIMS
    from lerobot_gralp.data.robomimic import object_in_gripper

    dims = ROBOSUITE_CACHED_OBJECT_DIMS["PickPlaceCan"]

    def stale_cache(f):  # as dataset_states_to_obs writes frame 0: values from the reset state's cache
        for demo in f["data"]:
            obj = f["data"][demo]["obs"]["object"][()]
            obj[0, dims] = obj[1, dims] + 0.05
            _replace(f, f"data/{demo}/obs/object", obj)

    src = rs["dir"] / rs["PickPlaceCan"]["robomimic_hdf5"]
    robomimic.convert(src, repo_id="local/test", root=tmp_path / "fresh", keep_after_success=True)
    assert read_gralp_meta(tmp_path / "fresh")["first_frame_cached_dims_recomputed"] == []  # written by the env
    stale = _edited(src, tmp_path / "stale.hdf5", stale_cache)
    robomimic.convert(stale, repo_id="local/test", root=tmp_path / "out", keep_after_success=True)
    ds, cols = load(tmp_path / "out")
    starts = np.concatenate([[0], np.cumsum(lengths(ds))[:-1]])
    env_state = cols["observation.environment_state"]
    np.testing.assert_array_equal(env_state, load(tmp_path / "fresh")[1]["observation.environment_state"])
    with h5py.File(stale, "r") as f:
        names = sorted(f["data"], key=lambda n: int(n[5:]))
        stored = np.concatenate([f["data"][d]["obs"]["object"][()] for d in names])
        eef = np.concatenate([np.concatenate([f["data"][d]["obs"]["robot0_eef_pos"][()],
                                              f["data"][d]["obs"]["robot0_eef_quat"][()]], axis=1) for d in names])
    for t in starts:
        np.testing.assert_allclose(env_state[t, dims], object_in_gripper(stored[t, 7:10], stored[t, 10:14],
                                                                         eef[t, :3], eef[t, 3:]), atol=1e-6)
    rest = np.ones(len(stored), bool)
    rest[starts] = False
    np.testing.assert_array_equal(env_state[rest], stored[rest].astype(np.float32))  # nothing else changed
    np.testing.assert_array_equal(env_state[starts][:, 7:], stored[starts][:, 7:].astype(np.float32))
    assert len(read_gralp_meta(tmp_path / "out")["first_frame_cached_dims_recomputed"]) == len(starts)


def test_robomimic_can_from_robosuite_before_1_5_is_converted_to_the_eval_envs_layout(rs, tmp_path):
    """RoboSuite < 1.5 stored [Can_pos, Can_quat, Can_to_eef (current frame)]; the converter gives exactly the
    1.5 layout and semantics the eval env emits ([Can_to_eef of the previous can pose, Can_pos, Can_quat])."""
    import robosuite.utils.transform_utils as T

    src = rs["dir"] / rs["PickPlaceCan"]["robomimic_hdf5"]  # written with RoboSuite 1.5

    def as_robosuite14(f):
        args = json.loads(f["data"].attrs["env_args"])
        f["data"].attrs["env_args"] = json.dumps({**args, "env_version": "1.4.1"})
        for demo in f["data"]:
            obs = f["data"][demo]["obs"]
            obj, eef_p, eef_q = obs["object"][()], obs["robot0_eef_pos"][()], obs["robot0_eef_quat"][()]
            rel_now = np.stack([np.concatenate(T.mat2pose(T.pose_in_A_to_pose_in_B(
                T.pose2mat((obj[t, 7:10], obj[t, 10:14])), T.pose_inv(T.pose2mat((eef_p[t], eef_q[t]))))))
                for t in range(len(obj))])
            _replace(f, f"data/{demo}/obs/object", np.concatenate([obj[:, 7:14], rel_now], axis=1))

    old = _edited(src, tmp_path / "old.hdf5", as_robosuite14)
    robomimic.convert(src, repo_id="local/test", root=tmp_path / "new", keep_after_success=True)
    robomimic.convert(old, repo_id="local/test", root=tmp_path / "old", keep_after_success=True)
    np.testing.assert_allclose(load(tmp_path / "old")[1]["observation.environment_state"],
                               load(tmp_path / "new")[1]["observation.environment_state"], atol=1e-6)
    assert read_gralp_meta(tmp_path / "old")["object_layout"] == "converted to RoboSuite 1.5's from 1.4.1's"

    def no_version(f):
        args = json.loads(f["data"].attrs["env_args"])
        args.pop("env_version")
        f["data"].attrs["env_args"] = json.dumps(args)

    with pytest.raises(DataError, match="no readable 'env_version'"):
        robomimic.convert(_edited(src, tmp_path / "nov.hdf5", no_version), repo_id="local/test", root=tmp_path / "n")


def test_unknown_filter_key(rs, tmp_path):
    with pytest.raises(DataError, match=r"mask/test.*no filter key 'test' \(available: \['train', 'valid'\]\)"):
        robomimic.convert(rs["dir"] / rs["Lift"]["robomimic_hdf5"], repo_id="local/test", root=tmp_path / "o",
                          filter_key="test")


@pytest.mark.parametrize("converter", ["robosuite", "robomimic"])
@pytest.mark.parametrize("damage", ["truncated", "not hdf5", "missing"])
def test_unreadable_files(rs, tmp_path, converter, damage):
    name = rs["Lift"]["demo_hdf5" if converter == "robosuite" else "robomimic_hdf5"]
    src = tmp_path / "broken.hdf5"
    if damage == "truncated":
        shutil.copy(rs["dir"] / name, src)
        _truncate(src)
    elif damage == "not hdf5":
        src.write_text("this is not an hdf5 file\n")
    module = robosuite_demo if converter == "robosuite" else robomimic
    with pytest.raises(DataError, match="broken.hdf5") as err:
        module.convert(src, repo_id="local/test", root=tmp_path / "out")
    expected = "no such file" if damage == "missing" else "cannot open as HDF5 (truncated or corrupt file?)"
    assert expected in str(err.value)
    assert nothing_at(tmp_path / "out")


def test_existing_root_is_refused_unless_overwrite(rs, tmp_path):
    src = rs["dir"] / rs["Lift"]["robomimic_hdf5"]
    root = tmp_path / "out"
    root.mkdir()
    (root / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="--overwrite"):
        robomimic.convert(src, repo_id="local/test", root=root)
    with pytest.raises(FileExistsError, match="not a LeRobotDataset"):  # --overwrite replaces datasets only
        robomimic.convert(src, repo_id="local/test", root=root, overwrite=True)
    assert (root / "keep.txt").exists()
    (root / "keep.txt").unlink()
    robomimic.convert(src, repo_id="local/test", root=root, overwrite=True)  # an empty folder may be replaced
    robomimic.convert(src, repo_id="local/test", root=root, overwrite=True)  # and a dataset
    assert (root / "meta" / "info.json").exists() and entries(tmp_path) == ["out"]


def _big_robomimic(src: Path, dst: Path, copies: int) -> int:
    """``src`` with its demos repeated ``copies`` times (demo_0 ... demo_<n copies - 1>); returns the demo count."""
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        demos = sorted(f["data"], key=lambda n: int(n[5:]))
        n = len(demos)
        for c in range(1, copies):
            for i, name in enumerate(demos):
                f.copy(f["data"][name], f["data"], name=f"demo_{c * n + i}")
        for key in list(f.get("mask", {})):
            del f["mask"][key]
        f["data"].attrs["total"] = sum(len(f["data"][d]["actions"]) for d in f["data"])
        return len(f["data"])


def test_robomimic_cli_bad_input_exits_2_naming_file_key_and_episode(rs, tmp_path):
    edit, key, episode, message = ROBOMIMIC_DEFECTS["nan"]
    src = _edited(rs["dir"] / rs["Lift"]["robomimic_hdf5"], tmp_path / "bad.hdf5", edit)
    proc = subprocess.run([str(BIN / "gralp-convert"), "robomimic", str(src), "--repo-id", "local/t", "--root",
                           str(tmp_path / "out")], env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "gralp-convert: error: file" in proc.stderr and "bad.hdf5" in proc.stderr
    assert last_line(proc).startswith("gralp-convert: error:")
    assert f"key '{key}'" in proc.stderr and f"episode {episode}" in proc.stderr and message in proc.stderr
    assert nothing_at(tmp_path / "out")


def test_robomimic_kill_mid_overwrite_keeps_the_old_dataset(rs, tmp_path):
    root = tmp_path / "out"
    robomimic.convert(rs["dir"] / rs["Lift"]["robomimic_hdf5"], repo_id="local/t", root=root)
    before = lengths(load(root)[0])
    big = tmp_path / "big.hdf5"
    _big_robomimic(rs["dir"] / rs["Lift"]["robomimic_hdf5"], big, copies=60)
    partial = kill_while_writing([str(BIN / "gralp-convert"), "robomimic", str(big), "--repo-id", "local/t",
                                  "--root", str(root), "--overwrite"], root)
    assert lengths(load(root)[0]) == before  # the old dataset is whole
    robomimic.convert(rs["dir"] / rs["Lift"]["robomimic_hdf5"], repo_id="local/t", root=root, overwrite=True)
    assert not partial.exists() and entries(tmp_path) == ["big.hdf5", "out"]


@pytest.mark.parametrize("defect", ["ragged", "unknown env"])
def test_cli_reports_bad_input_and_exits_2_naming_file_key_and_episode(rs, tmp_path, defect):
    edit, key, episode, message = DEMO_DEFECTS[defect]
    src = _edited(rs["dir"] / rs["Lift"]["demo_hdf5"], tmp_path / "bad.hdf5", edit)
    proc = subprocess.run([str(BIN / "gralp-convert"), "robosuite", str(src), "--repo-id", "local/t", "--root",
                           str(tmp_path / "out")], env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "gralp-convert: error: file" in proc.stderr and "bad.hdf5" in proc.stderr
    assert last_line(proc).startswith("gralp-convert: error:")  # its own message, not a traceback
    assert f"key '{key}'" in proc.stderr and message in proc.stderr
    assert episode is None or f"episode {episode}" in proc.stderr
    assert nothing_at(tmp_path / "out")


def test_kill_mid_write_leaves_nothing_at_root(rs, tmp_path):
    root = tmp_path / "out"
    partial = kill_while_writing([str(BIN / "gralp-convert"), "robosuite",
                                  str(rs["dir"] / rs["PickPlaceCan"]["demo_hdf5"]), "--repo-id", "local/t",
                                  "--root", str(root)], root)  # replaying and writing episodes when killed
    assert not root.exists()
    # The next write to the same root removes the dead writer's temp folder.
    from lerobot_gralp.data.layout import Layout
    from lerobot_gralp.data.writer import Episode, reward_done_success, write_lerobot_dataset

    frames = {"observation.state": np.zeros((3, 2), np.float32), "action": np.zeros((3, 1), np.float32),
              **reward_done_success(np.zeros(3), terminal_at_end=False, success=np.zeros(3))}
    write_lerobot_dataset([Episode(frames, "t")], repo_id="local/t", root=root, fps=10,
                          layout=Layout(state_dim=2, action_dim=1))
    assert root.exists() and not partial.exists()


# ----------------------------------------------------------------------------------------------
# collector
# ----------------------------------------------------------------------------------------------
def test_collector_keeps_failures_and_records_seeds(tmp_path, capsys):
    root = tmp_path / "mixed"
    code = collect_main(["robosuite", "--task", "Lift", "--episodes", "3", "--seed", "5", "--horizon", "30",
                         "--keep-failures", "--repo-id", "local/test", "--root", str(root)])
    out = capsys.readouterr().out
    assert code == 0 and "0/3 attempts successful (0.0%), 3 episodes kept" in out  # 30 steps are too few
    ds, a = load(root)
    assert lengths(ds) == [30, 30, 30] and not a["next.done"].any() and not a["next.success"].any()
    meta = read_gralp_meta(root)
    assert meta["stats"]["seeds"] == [5, 6, 7] and meta["stats"]["success"] == [False] * 3
    assert meta["control_freq"] == 20 and meta["arm_controller"]["kp"] == 150  # gralp-eval compares these
    # without --keep-failures the failures are retried and, here, never succeed
    code = collect_main(["robosuite", "--task", "Lift", "--episodes", "2", "--horizon", "30", "--max-attempts", "2",
                         "--repo-id", "local/test", "--root", str(tmp_path / "none")])
    captured = capsys.readouterr()
    assert code == 2 and "only 0 of the 2 episodes asked for succeeded in 2 attempts" in captured.err
    assert nothing_at(tmp_path / "none")
    # --max-attempts cannot apply with --keep-failures: refused, not silently ignored
    code = collect_main(["robosuite", "--task", "Lift", "--episodes", "2", "--keep-failures", "--max-attempts", "5",
                         "--repo-id", "local/test", "--root", str(tmp_path / "both")])
    captured = capsys.readouterr()
    assert code == 2 and "--max-attempts 5 has no effect with --keep-failures" in captured.err, captured.err
    assert nothing_at(tmp_path / "both")


def test_collector_fails_on_fewer_successes_unless_allowed(tmp_path, capsys):
    args = ["robosuite", "--task", "Lift", "--episodes", "2", "--max-attempts", "1", "--repo-id", "local/test"]
    code = collect_main([*args, "--root", str(tmp_path / "strict")])
    err = capsys.readouterr().err
    assert code == 2 and "only 1 of the 2 episodes asked for succeeded in 1 attempts" in err, err
    assert "nothing written" in err and nothing_at(tmp_path / "strict")
    code = collect_main([*args, "--allow-fewer", "--root", str(tmp_path / "fewer")])
    captured = capsys.readouterr()
    assert code == 0 and "writing those 1 (--allow-fewer)" in captured.err and "1 episodes kept" in captured.out
    assert len(lengths(load(tmp_path / "fewer")[0])) == 1


def test_collector_early_close_records_flawed_attempts(tmp_path, capsys):
    """--early-close 1: every episode holds two closing runs (the miss, then the grasp), the setting is in
    meta/gralp.json, and a negative count is bad input (exit 2, nothing written)."""
    root = tmp_path / "flawed"
    code = collect_main(["robosuite", "--task", "Lift", "--episodes", "2", "--seed", "3", "--early-close", "1",
                         "--repo-id", "local/test", "--root", str(root)])
    assert code == 0
    ds, a = load(root)
    assert read_gralp_meta(root)["early_close"] == 1 and a["next.success"].sum() == 2
    ends = np.cumsum(lengths(ds))
    for start, end in zip([0, *ends[:-1]], ends, strict=True):
        closing = (a["action"][start:end, 6] > 0).astype(int)
        assert np.count_nonzero(np.diff(closing) == 1) == 2  # closes, opens again, closes
    capsys.readouterr()
    code = collect_main(["robosuite", "--task", "Lift", "--episodes", "1", "--early-close", "-1",
                         "--repo-id", "local/test", "--root", str(tmp_path / "bad")])
    assert code == 2 and "--early-close must be >= 0, got -1" in capsys.readouterr().err
    assert nothing_at(tmp_path / "bad")


def test_collector_removes_what_a_killed_raw_hdf5_run_left(tmp_path):
    raw = tmp_path / "raw" / "demo.hdf5"
    raw.parent.mkdir()
    (raw.parent / ".demo.hdf5.partial-999").write_bytes(b"half a file")  # a killed run's unfinished demo.hdf5
    (raw.parent / ".demo.hdf5.raw-abc").mkdir()  # and its DataCollectionWrapper folder
    code = collect_main(["robosuite", "--task", "Lift", "--episodes", "1", "--raw-hdf5", str(raw),
                         "--repo-id", "local/test", "--root", str(tmp_path / "ds")])
    assert code == 0 and raw.is_file() and entries(raw.parent) == ["demo.hdf5"]


def test_collector_kill_mid_write_leaves_nothing_at_root(tmp_path):
    root = tmp_path / "out"
    partial = kill_while_writing([str(BIN / "gralp-collect"), "robosuite", "--task", "Lift", "--episodes", "40",
                                  "--repo-id", "local/t", "--root", str(root)], root, settle=3.0)
    assert not root.exists()
    check_target(root, overwrite=False)  # the next run to this root removes the dead collector's folder
    assert not partial.exists()


def test_collector_noise_is_seeded(tmp_path):
    """--noise perturbs the arm actions reproducibly: the same seed gives the same noisy episode."""
    base = ["robosuite", "--task", "Lift", "--episodes", "1", "--seed", "3", "--keep-failures", "--repo-id",
            "local/test"]
    for name, extra in (("a", ["--noise", "0.3"]), ("b", ["--noise", "0.3"]), ("clean", [])):
        assert collect_main([*base, *extra, "--root", str(tmp_path / name)]) == 0
    _, a = load(tmp_path / "a")
    _, b = load(tmp_path / "b")
    _, clean = load(tmp_path / "clean")
    np.testing.assert_array_equal(a["action"], b["action"])
    np.testing.assert_array_equal(a["observation.state"], b["observation.state"])
    n = min(len(a["action"]), len(clean["action"]))
    arm_diff = np.abs(a["action"][:n, :6] - clean["action"][:n, :6])
    assert arm_diff.mean() > 0.05 and np.array_equal(a["observation.state"][0], clean["observation.state"][0])


def test_collector_varied_records_each_episode_style(tmp_path):
    """--varied: one style per attempt, drawn from its seed and recorded per episode; the same seed repeats it."""
    from lerobot_gralp.data.scripted import LiftExpert, draw_style

    base = ["robosuite", "--task", "Lift", "--episodes", "2", "--seed", "4", "--keep-failures", "--horizon", "40",
            "--varied", "--repo-id", "local/test"]
    for name in ("a", "b"):
        assert collect_main([*base, "--root", str(tmp_path / name)]) == 0
    meta = read_gralp_meta(tmp_path / "a")
    assert meta["varied"] is True
    expected = [draw_style(np.random.default_rng(s), LiftExpert.HOVER_RANGE).to_dict() for s in (4, 5)]
    assert json.loads(json.dumps(expected)) == meta["stats"]["styles"]
    _, a = load(tmp_path / "a")
    _, b = load(tmp_path / "b")
    np.testing.assert_array_equal(a["action"], b["action"])
    assert meta["pause_prob"] == 0.03
    # --pause-prob 0: the same styles without their pauses, recorded as such
    assert collect_main([*base, "--pause-prob", "0", "--root", str(tmp_path / "still")]) == 0
    meta = read_gralp_meta(tmp_path / "still")
    assert meta["pause_prob"] == 0.0
    assert meta["stats"]["styles"] == [{**style, "pause_prob": 0.0} for style in json.loads(json.dumps(expected))]


def test_collector_pause_prob_needs_varied(tmp_path, capsys):
    base = ["robosuite", "--task", "Lift", "--episodes", "1", "--repo-id", "local/test", "--root", str(tmp_path / "d")]
    assert collect_main([*base, "--pause-prob", "0"]) == 2
    assert "--pause-prob needs --varied" in capsys.readouterr().err
    assert collect_main([*base, "--varied", "--pause-prob", "1"]) == 2
    assert "--pause-prob must be in [0, 1), got 1.0" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_images_collected_and_replayed_as_video(tmp_path):
    """--images: 84x84 agentview frames stored as video by the collector and by the replay converter."""
    raw = tmp_path / "demo.hdf5"
    assert collect_main(["robosuite", "--task", "Lift", "--episodes", "1", "--images", "--raw-hdf5", str(raw),
                         "--repo-id", "local/test", "--root", str(tmp_path / "collected")]) == 0
    assert convert_main(["robosuite", str(raw), "--images", "agentview", "--repo-id", "local/test",
                         "--root", str(tmp_path / "converted")]) == 0
    from lerobot.datasets import LeRobotDataset

    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

    a = LeRobotDataset("local/test", root=tmp_path / "collected")
    b = LeRobotDataset("local/test", root=tmp_path / "converted")
    key = "observation.images.agentview"
    assert a.meta.features[key]["dtype"] == b.meta.features[key]["dtype"] == "video"
    assert tuple(a.meta.features[key]["shape"]) == (84, 84, 3)
    env = RobosuiteGymEnv(task="Lift", obs_type="state+pixels", render_mode=None)
    obs, _ = env.reset(seed=0)
    env.close()
    first = obs["pixels"]["agentview"].astype(np.float32) / 255  # the live env's frame at the same state
    for ds in (a, b):
        frames = [ds[i][key] for i in (0, len(ds) // 2, len(ds) - 1)]
        assert all(f.shape == (3, 84, 84) and f.dtype == torch.float32 for f in frames)
        decoded = frames[0].permute(1, 2, 0).numpy()
        assert np.abs(decoded - first).mean() < 0.03  # lossy video codec
        assert np.abs(frames[0] - frames[-1]).mean() > 0.005  # the scene changed
    np.testing.assert_allclose(a[len(a) - 1][key].numpy(), b[len(b) - 1][key].numpy(), atol=0.02)


# ----------------------------------------------------------------------------------------------
# training batches with H-step deltas
# ----------------------------------------------------------------------------------------------
def test_training_batch_with_horizon_deltas(rs, tmp_path):
    from lerobot.datasets import LeRobotDataset

    m = rs["PickPlaceCan"]
    root = tmp_path / "can"
    robosuite_demo.convert(rs["dir"] / m["demo_hdf5"], repo_id="local/can", root=root)
    fps = 20
    deltas = {
        "observation.state": [i / fps for i in range(-24, 9)],
        "observation.environment_state": [i / fps for i in range(-24, 9)],
        "action": [i / fps for i in range(-24, 8)],
        "next.reward": [i / fps for i in range(0, 8)],
    }
    ds = LeRobotDataset("local/can", root=root, delta_timestamps=deltas)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    assert batch["observation.state"].shape == (8, 33, 9)
    assert batch["observation.environment_state"].shape == (8, 33, 14)
    assert batch["action"].shape == (8, 32, 7) and batch["next.reward"].shape == (8, 8)
    assert batch["observation.state_is_pad"].shape == (8, 33) and batch["action_is_pad"].shape == (8, 32)
    # a frame near an episode start pads the past; the real frames match the un-windowed dataset
    item = ds[3]
    assert item["observation.state_is_pad"][:21].all() and not item["observation.state_is_pad"][21:].any()
    plain = LeRobotDataset("local/can", root=root)
    np.testing.assert_array_equal(item["observation.state"][24].numpy(), plain[3]["observation.state"].numpy())
    np.testing.assert_array_equal(item["action"][24:].numpy(), torch.stack([plain[i]["action"] for i in
                                                                           range(3, 11)]).numpy())
