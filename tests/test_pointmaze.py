"""The stitching test's pieces: maze geometry and the waypoint controller against values worked out by hand, the
``pointmaze`` eval env (checker, seeding, success, layout), ``gralp-collect pointmaze`` on real rollouts (reward
from the fixed goal, no terminals, segments within reach, the stitching check) and its Minari copy converted
back by ``gralp-convert minari`` frame for frame, with the Dict rule, ``--env`` and the refusals."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest

from lerobot_gralp.data import minari as minari_conv
from lerobot_gralp.data import pointmaze as collect
from lerobot_gralp.data.layout import dict_observation_keys, flatten_dict_observation, pointmaze_layout
from lerobot_gralp.data.writer import DataError, read_gralp_meta
from lerobot_gralp.envs.maze import MAZES, WaypointController, evaluation_starts, get_maze, task_text

UMAZE, MEDIUM = MAZES["umaze"], MAZES["medium"]
FRAME_KEYS = ("observation.state", "observation.environment_state", "action", "next.reward", "next.done",
              "next.success", "episode_index", "frame_index")


# ----------------------------------------------------------------------------------------------
# Geometry and controller, by hand
# ----------------------------------------------------------------------------------------------
def test_umaze_distances_path_and_starts_by_hand():
    # U maze free cells: (1,1) (1,2) (1,3) / (2,3) / (3,1) (3,2) (3,3); the goal (1,1) is one end of the U
    assert UMAZE.distances((1, 1)) == {(1, 1): 0, (1, 2): 1, (1, 3): 2, (2, 3): 3, (3, 3): 4, (3, 2): 5, (3, 1): 6}
    assert UMAZE.path((1, 1), (3, 1)) == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert UMAZE.path((2, 3), (2, 3)) == [(2, 3)]
    # more than max_segment = 2 moves from the goal (1,1): 3, 6, 5, 4 moves
    assert UMAZE.goal_cell == (1, 1)
    assert evaluation_starts(UMAZE) == [(2, 3), (3, 1), (3, 2), (3, 3)]
    assert evaluation_starts(UMAZE, longest_segment=4) == [(3, 1), (3, 2)]
    with pytest.raises(ValueError, match="wall"):
        UMAZE.distances((0, 0))


def test_cell_coordinates_are_gymnasium_robotics():
    # medium is 8 x 8: cell (6, 6) -> x = 6.5 - 4 = 2.5, y = 4 - 6.5 = -2.5
    np.testing.assert_allclose(MEDIUM.goal_xy, [2.5, -2.5])
    np.testing.assert_allclose(UMAZE.cell_to_xy((1, 1)), [-1.0, 1.0])  # 5 x 5: 1.5 - 2.5, 2.5 - 1.5
    for cell in MEDIUM.free_cells:
        assert MEDIUM.xy_to_cell(MEDIUM.cell_to_xy(cell) + [0.49, -0.49]) == cell
    assert MEDIUM.xy_to_cell([2.5 + 0.51, -2.5]) == (6, 7)
    env = _env("medium")
    try:  # the same formula as the maze gymnasium-robotics builds
        for cell in [(1, 1), (6, 6), (3, 4)]:
            np.testing.assert_allclose(env.sim.maze.cell_rowcol_to_xy(np.array(cell)), MEDIUM.cell_to_xy(cell))
    finally:
        env.close()


def test_waypoint_controller_by_hand():
    c = WaypointController(UMAZE)  # kp 10, kd 1
    goal = UMAZE.cell_to_xy((3, 1))
    start = UMAZE.cell_to_xy((1, 1))
    # at (1,1)'s centre the next cell is (1,2), one cell to the right: 10 * (1, 0) clipped to 1
    np.testing.assert_allclose(c(start, np.zeros(2), (3, 1), goal), [1.0, 0.0])
    # 0.05 left of (1,3)'s centre, heading for (3,2): the next cell is (2,3), one cell down, so the waypoint is
    # 0.05 right and 1 down: 10 * (0.05, -1) - 1 * (0.9, -9.5) = (-0.4, -0.5)
    pos = UMAZE.cell_to_xy((1, 3)) - [0.05, 0.0]
    np.testing.assert_allclose(c(pos, np.array([0.9, -9.5]), (3, 2), goal), [-0.4, -0.5], atol=1e-12)
    # the goal cell's neighbour heads for the goal point itself, not a cell centre
    near = UMAZE.cell_to_xy((3, 2))
    off_centre_goal = goal + [0.02, 0.03]
    np.testing.assert_allclose(c(near, np.zeros(2), (3, 1), off_centre_goal),
                               np.clip(10 * (off_centre_goal - near), -1, 1))


def test_dict_observation_rule():
    assert dict_observation_keys(["desired_goal", "observation", "achieved_goal"]) == (
        ["observation"], ["achieved_goal", "desired_goal"])
    assert dict_observation_keys(["zeta", "observation", "desired_goal", "alpha"]) == (
        ["observation"], ["desired_goal", "alpha", "zeta"])
    assert dict_observation_keys(["b", "a"]) == (["a", "b"], [])
    obs = {"observation": np.arange(4.0), "desired_goal": np.array([8.0, 9.0]), "achieved_goal": np.array([6.0, 7.0]),
           "extra": np.array([[1.0, 2.0], [3.0, 4.0]])}
    state, env_state = flatten_dict_observation(obs)
    np.testing.assert_array_equal(state, [0, 1, 2, 3])
    np.testing.assert_array_equal(env_state, [6, 7, 8, 9, 1, 2, 3, 4])  # goals first, then the rest, C order
    batch = {k: np.stack([v, v + 10]) for k, v in obs.items()}
    state, env_state = flatten_dict_observation(batch, batch_dims=1)
    assert state.shape == (2, 4) and env_state.shape == (2, 8) and state.dtype == np.float32
    np.testing.assert_array_equal(env_state[1], [16, 17, 18, 19, 11, 12, 13, 14])


def test_stitching_check_by_hand():
    # medium: a segment from (1,1) through (1,2), (2,2), (3,2) that reaches its goal (3,3) on frame 4, where the
    # next segment starts (the arrival frame belongs to both): 4 moves; the next goes via (3,4) to (2,4), 2 moves
    # from (3,3), and ends back at (3,4), 1 move from where it started
    xy = MEDIUM.cell_to_xy
    positions = np.stack([xy((1, 1)), xy((1, 2)), xy((2, 2)), xy((3, 2)),  # segment 1: frames 0-4
                          xy((3, 3)), xy((3, 4)), xy((2, 4)), xy((3, 4))])  # segment 2: frames 4-7, 0, 1, 2, 1 moves
    to_end, farthest = collect.segment_lengths(MEDIUM, positions, [0, 4])
    assert to_end == [4, 1] and farthest == [4, 2]
    check = collect.stitching_check(MEDIUM, [positions], [[0, 4]])
    assert (check["longest_segment"], check["longest_reach"], check["nearest_start"], check["ok"]) == (4, 4, 5, True)
    # one segment that wanders 5 moves from its first cell breaks it: the nearest start is 5 moves from the goal
    far = np.stack([xy(c) for c in MEDIUM.path((1, 1), (3, 4))])  # (1,1) (1,2) (2,2) (3,2) (3,3) (3,4): 5 moves
    assert not collect.stitching_check(MEDIUM, [far], [[0]])["ok"]
    assert "FAILS" in collect.format_check(collect.stitching_check(MEDIUM, [far], [[0]]))
    # wandering 5 moves out and back to 1 move from the start counts by its reach, not by where it ended
    back = np.concatenate([far, np.stack([xy(c) for c in MEDIUM.path((3, 3), (1, 2))])])
    check = collect.stitching_check(MEDIUM, [back], [[0]])
    assert (check["longest_segment"], check["longest_reach"], check["ok"]) == (1, 5, False)


# ----------------------------------------------------------------------------------------------
# The eval env
# ----------------------------------------------------------------------------------------------
def _env(maze="medium", **kwargs):
    from lerobot_gralp.envs.pointmaze_env import PointMazeGoalEnv

    return PointMazeGoalEnv(maze, **{"render_mode": None, **kwargs})


def test_env_passes_gymnasium_checker_and_renders():
    from gymnasium.utils.env_checker import check_env

    env = _env("umaze", render_mode="rgb_array", width=64, height=48)
    try:
        check_env(env, skip_render_check=False)
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    finally:
        env.close()


def test_env_seeding_starts_and_layout():
    from lerobot_gralp.envs.pointmaze import PointMazeEnvConfig

    env = _env("medium")
    try:
        starts = set(evaluation_starts(MEDIUM))
        seen = []
        for seed in range(40):
            obs, info = env.reset(seed=seed)
            seen.append(MEDIUM.xy_to_cell(obs["agent_pos"][:2]))
            assert info == {"is_success": False}
        assert set(seen) <= starts and len(set(seen)) > 5  # only evaluation starts, and many of them
        # what lerobot-eval reads from each env: its horizon and the task string (the datasets')
        assert (env._max_episode_steps, env.task, env.task_description) == (600, "medium", task_text("medium"))
        rollouts = []
        for _ in range(2):
            obs, _ = env.reset(seed=7)
            traj = [obs["agent_pos"]]
            for t in range(20):
                obs, *_ = env.step(np.array([np.sin(t), np.cos(t)], dtype=np.float32))
                traj.append(obs["agent_pos"])
            rollouts.append(np.stack(traj))
        np.testing.assert_array_equal(rollouts[0], rollouts[1])
        other, _ = env.reset(seed=8)
        assert not np.array_equal(other["agent_pos"], rollouts[0][0])
        # layout: the config's features, the converter's layout, and gymnasium-robotics' own observation
        obs, _ = env.reset(seed=3)
        cfg, layout = PointMazeEnvConfig(maze="medium"), pointmaze_layout()
        for key, feature in cfg.features.items():
            want = (layout.action_dim,) if key == "action" else obs[key].shape
            assert feature.shape == want
        assert (layout.state_dim, layout.environment_state_dim) == (4, 4)
        obs, *_ = env.step(np.zeros(2))
        assert obs["agent_pos"].dtype == np.float32
        np.testing.assert_allclose(obs["environment_state"][:2], obs["agent_pos"][:2])
        np.testing.assert_array_equal(obs["environment_state"][2:], np.float32(MEDIUM.goal_xy))  # fixed, no noise
        np.testing.assert_allclose(env.sim.goal, MEDIUM.goal_xy)
    finally:
        env.close()


def test_env_success_reward_and_termination():
    env = _env("medium")
    try:
        obs, info = env.reset(seed=0, options={"start_cell": MEDIUM.goal_cell})  # +-0.25 noise: within 0.354
        assert info["is_success"]
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        assert (reward, terminated, truncated, info["is_success"]) == (1.0, True, False, True)
        obs, _ = env.reset(seed=0, options={"start_cell": (1, 1)})
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        assert (reward, terminated, info["is_success"]) == (0.0, False, False)
        # the collector's env never terminates, and truncates at episode_length
        cont = _env("medium", terminate_on_success=False, episode_length=3)
        cont.reset(seed=0, options={"start_cell": MEDIUM.goal_cell})
        flags = [cont.step(np.zeros(2, dtype=np.float32))[1:4] for _ in range(3)]
        assert flags == [(1.0, False, False), (1.0, False, False), (1.0, False, True)]
        cont.close()
    finally:
        env.close()


def test_goal_radius_is_half_a_cell_by_hand():
    """Reward and success within 0.5 of the goal: the point held (zero velocity, zero force) at 0.48 and 0.52."""
    env = _env("medium")
    try:
        for offset, inside in ((0.48, True), (0.52, False)):
            env.reset(seed=0, options={"start_cell": MEDIUM.goal_cell})
            point = env.sim.point_env
            point.set_state(np.array([*(MEDIUM.goal_xy + [0.0, offset])]), np.zeros(2))
            _, reward, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
            assert (reward, terminated, info["is_success"]) == (float(inside), inside, inside), offset
    finally:
        env.close()


def test_the_controller_reaches_the_goal_from_every_start():
    """The expert the data imitates does solve the eval task (so failures are the policy's, not the maze's)."""
    env = _env("medium")
    controller = WaypointController(MEDIUM)
    try:
        for cell in evaluation_starts(MEDIUM)[::4]:
            obs, _ = env.reset(seed=1, options={"start_cell": cell})
            for _ in range(MEDIUM.episode_length):
                s = obs["agent_pos"]
                obs, reward, terminated, truncated, _ = env.step(controller(s[:2], s[2:], MEDIUM.goal_cell, env.goal))
                if terminated or truncated:
                    break
            assert terminated, f"the controller did not reach the goal from {cell}"
    finally:
        env.close()


# ----------------------------------------------------------------------------------------------
# Collector and the Minari round trip
# ----------------------------------------------------------------------------------------------
def _load(root, repo_id="local/pm"):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    return {k: np.asarray(ds.hf_dataset.with_format("numpy")[k]) for k in FRAME_KEYS}, ds


def _collect_args(tmp_path, **kwargs) -> argparse.Namespace:
    # seed 10: both episodes pass through the goal
    base = dict(maze="medium", episodes=2, steps_per_episode=300, seed=10, noise=0.3, max_segment=None,
                minari_dataset_id="gralp-test/pointmaze-medium/random-goals-v0", minari_root=str(tmp_path / "minari"),
                root=str(tmp_path / "pm"), repo_id="local/pm", overwrite=False)
    return argparse.Namespace(**{**base, **kwargs})


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pointmaze")
    args = _collect_args(tmp)
    summary = collect.run(args)
    return {"args": args, "summary": summary, "root": tmp / "pm",
            "minari": tmp / "minari" / "gralp-test" / "pointmaze-medium" / "random-goals-v0", "tmp": tmp}


def test_collector_frames_reward_and_segments(collected):
    frames, ds = _load(collected["root"])
    meta = read_gralp_meta(collected["root"])
    assert ds.fps == 100 and len(frames["action"]) == 600 and ds.meta.total_episodes == 2
    assert not frames["next.done"].any()  # time-outs, not terminals
    goal = MEDIUM.goal_xy
    for ep in range(2):
        sel = frames["episode_index"] == ep
        pos = frames["observation.state"][sel][:, :2]
        env_state = frames["observation.environment_state"][sel]
        np.testing.assert_array_equal(env_state[:, :2], pos)
        np.testing.assert_array_equal(env_state[:, 2:], np.broadcast_to(np.float32(goal), (300, 2)))
        # reward t is for where action t led: the next frame's position, within 0.5 of the ONE fixed goal
        reached = np.linalg.norm(pos[1:] - goal, axis=1) <= 0.5
        np.testing.assert_array_equal(frames["next.reward"][sel][:-1] > 0, reached)
        np.testing.assert_array_equal(frames["next.success"][sel], frames["next.reward"][sel] > 0)
        assert np.abs(frames["action"][sel]).max() <= 1.0
        segments = meta["segments"][ep]
        assert segments[0][0] == 0 and len(segments) > 2
        for (first, *goal_cell), nxt in zip(segments, [*segments[1:], [300]], strict=True):
            start_cell = MEDIUM.xy_to_cell(pos[first])
            assert 1 <= MEDIUM.distances(start_cell)[tuple(goal_cell)] <= MEDIUM.max_segment
            if nxt[0] < 300:  # a finished segment ends within 0.5 of its goal cell's centre
                end = MEDIUM.cell_to_xy(tuple(goal_cell))
                assert np.linalg.norm(pos[nxt[0]] - end) <= 0.5 < np.linalg.norm(pos[nxt[0] - 1] - end)
    check = meta["stitching_check"]
    assert check["ok"] and check["longest_reach"] <= MEDIUM.max_segment < check["nearest_start"]
    assert meta["seeds"] == [10, 11] and meta["maze"] == "medium"
    assert set(ds.meta.tasks.index) == {task_text("medium")}


def test_collector_is_deterministic(collected, tmp_path):
    collect.run(_collect_args(tmp_path, minari_dataset_id=None, episodes=1))
    a, _ = _load(collected["root"])
    b, _ = _load(tmp_path / "pm")
    for key in FRAME_KEYS:
        np.testing.assert_array_equal(b[key], a[key][a["episode_index"] == 0])


def test_minari_round_trip_is_the_collected_data_frame_for_frame(collected, tmp_path):
    import minari

    source = minari.MinariDataset(collected["minari"] / "data")
    assert source.env_spec.id == "gralp/PointMaze_Medium-v0" and source.total_episodes == 2
    ep = next(source.iterate_episodes([0]))
    assert set(ep.observations) == {"observation", "achieved_goal", "desired_goal"}
    assert len(ep.observations["observation"]) == 301 and ep.truncations[-1] and not ep.terminations.any()
    ref, _ = _load(collected["root"])
    for ep in range(2):  # the data exercise the success flag: each episode enters and leaves the goal
        assert 0 < ref["next.success"][ref["episode_index"] == ep].sum() < 300
    for env in (None, "pointmaze", "generic"):  # inferred; forced; the generic Dict rule gives the same layout
        out = tmp_path / f"conv-{env}"
        minari_conv.convert(collected["minari"], repo_id="local/pmc", root=out, env=env)
        got, ds = _load(out, "local/pmc")
        assert ds.fps == 100
        for key in FRAME_KEYS:
            np.testing.assert_array_equal(got[key], ref[key], err_msg=f"{env}: {key}")
        meta = read_gralp_meta(out)
        assert meta["observation_keys"] == {"observation.state": [["observation", [4]]],
                                            "observation.environment_state": [["achieved_goal", [2]],
                                                                              ["desired_goal", [2]]]}
        assert meta["env"] == (env or "pointmaze")
    assert read_gralp_meta(tmp_path / "conv-None")["maze"] == "medium"
    assert read_gralp_meta(tmp_path / "conv-generic")["fps_from"] == "render_fps of gralp/PointMaze_Medium-v0"


def _minari_copy(collected, tmp_path, edit=None) -> object:
    dst = tmp_path / "m"
    shutil.copytree(collected["minari"], dst)
    if edit is not None:
        path = dst / "data" / "metadata.json"
        meta = json.loads(path.read_text())
        edit(meta)
        path.write_text(json.dumps(meta))
    return dst


def test_minari_env_override_and_refusals(collected, tmp_path):
    d = _minari_copy(collected, tmp_path)
    with pytest.raises(DataError, match="--env pen disagrees with the dataset's env spec 'gralp/PointMaze_Medium-v0'"):
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x", env="pen")

    def discrete_actions(meta):
        meta["action_space"] = json.dumps({"type": "Discrete", "dtype": "int64", "start": 0, "n": 4})
    d = _minari_copy(collected, tmp_path / "a", discrete_actions)
    with pytest.raises(DataError, match="only Box spaces") as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x")
    assert "metadata.json" in str(info.value) and "action_space" in str(info.value)
    assert not (tmp_path / "x").exists()

    def unknown_env(meta):  # an env this machine cannot make: its frame rate must be given
        spec = json.loads(meta["env_spec"])
        spec.update(id="SomeLab/Unknown-v0", entry_point="not_a_module:Env", kwargs={})
        meta["env_spec"], meta["dataset_id"] = json.dumps(spec), "somelab/unknown/play-v0"
    d = _minari_copy(collected, tmp_path / "b", unknown_env)
    with pytest.raises(DataError, match="cannot tell the dataset's control rate.*pass --fps"):
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x")
    minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x", fps=50)
    meta = read_gralp_meta(tmp_path / "x")
    assert (meta["env"], meta["fps_from"], meta["dataset_id"]) == ("generic", "--fps", "somelab/unknown/play-v0")


def test_gymnasium_robotics_pointmaze_spec_with_its_sparse_reward(collected, tmp_path):
    """Minari's own PointMaze datasets name ``PointMaze_Medium-v3`` with ``reward_type="sparse"``: not refused (only
    sparse Adroit is), the maze read from the id, the frames those of the source."""
    def gymnasium_spec(meta):
        spec = json.loads(meta["env_spec"])
        spec.update(id="PointMaze_Medium-v3", entry_point="gymnasium_robotics.envs.maze.point_maze:PointMazeEnv",
                    kwargs={"reward_type": "sparse", "continuing_task": True})
        meta["env_spec"], meta["dataset_id"] = json.dumps(spec), "D4RL/pointmaze/medium-v2"
    d = _minari_copy(collected, tmp_path, gymnasium_spec)
    minari_conv.convert(d, repo_id="local/pmc", root=tmp_path / "out")
    got, ref = _load(tmp_path / "out", "local/pmc")[0], _load(collected["root"])[0]
    for key in FRAME_KEYS:
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    meta = read_gralp_meta(tmp_path / "out")
    assert (meta["maze"], meta["env"]) == ("medium", "pointmaze")
    with pytest.raises(DataError, match="--fps sets the frame rate of generic datasets only"):
        minari_conv.convert(d, repo_id="local/pmc", root=tmp_path / "out2", fps=30)


def test_generic_reader_refuses_bad_episodes_naming_file_key_and_episode(collected, tmp_path):
    import h5py

    d = _minari_copy(collected, tmp_path)
    with h5py.File(d / "data" / "main_data.hdf5", "r+") as f:
        obs = f["episode_1/observations/observation"]
        poisoned = obs[()]
        poisoned[7, 2] = np.nan
        obs[...] = poisoned
    with pytest.raises(DataError, match="non-finite value") as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x")
    message = str(info.value)
    assert "main_data.hdf5" in message and "observations/observation" in message and "episode 1" in message
    assert not (tmp_path / "x").exists()
    d = _minari_copy(collected, tmp_path / "b")
    with h5py.File(d / "data" / "main_data.hdf5", "r+") as f:
        rewards = f["episode_0/rewards"][()]
        del f["episode_0/rewards"]
        f["episode_0/rewards"] = rewards[:-3]  # 297 rewards for 300 actions
    with pytest.raises(DataError, match=r"expected shape \(298, 2\)|ragged|expected shape") as info:
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x")
    assert "episode 0" in str(info.value)


def test_pointmaze_spec_with_other_spaces_is_refused(fx, tmp_path):
    """A PointMaze env id on data without gymnasium-robotics' keys (here Adroit pen's Box observations)."""
    from test_d4rl_data import _set_minari_metadata, minari_dir

    d = tmp_path / "pen"
    shutil.copytree(minari_dir(fx, "pen"), d)
    spec = json.loads((d / "data" / "metadata.json").read_text())["env_spec"]
    _set_minari_metadata(d, env_spec=spec.replace("AdroitHandPen-v1", "PointMaze_UMaze-v3"))
    with pytest.raises(DataError, match="a PointMaze dataset must have gymnasium-robotics' spaces"):
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x")
    with pytest.raises(DataError, match="--env pen disagrees"):  # what the spec says is not overridden silently
        minari_conv.convert(d, repo_id="local/x", root=tmp_path / "x", env="pen")
    assert not (tmp_path / "x").exists()


def test_cli_collect_pointmaze_prints_the_check(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from conftest import subprocess_env

    exe = Path(sys.executable).parent / "gralp-collect"
    proc = subprocess.run([str(exe), "pointmaze", "--maze", "umaze", "--episodes", "1", "--steps-per-episode", "50",
                           "--root", str(tmp_path / "u"), "--repo-id", "local/u"], capture_output=True, text=True,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "stitching check" in proc.stdout and "wrote 1 episodes, 50 frames at 100 fps" in proc.stdout
    bad = subprocess.run([str(exe), "pointmaze", "--maze", "umaze", "--episodes", "0", "--root", str(tmp_path / "v"),
                          "--repo-id", "local/v"], capture_output=True, text=True, env=subprocess_env())
    assert bad.returncode == 2 and "--episodes must be >= 1" in bad.stderr and not (tmp_path / "v").exists()


def test_get_maze_names_the_choices():
    with pytest.raises(ValueError, match="umaze, medium, large"):
        get_maze("huge")


def test_stitching_figure_from_the_recorded_data(collected, tmp_path, monkeypatch, capsys):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import fig_stitching

    episodes, meta = fig_stitching.dataset_positions(collected["root"])
    frames, _ = _load(collected["root"])
    for ep, xy in enumerate(episodes):
        np.testing.assert_array_equal(xy, frames["observation.state"][frames["episode_index"] == ep][:, :2])
    figure, record = tmp_path / "s.png", tmp_path / "s.json"
    monkeypatch.setattr(sys, "argv", ["fig_stitching.py", "--data", str(collected["root"]), "--figure", str(figure),
                                      "--record", str(record), "--data-policy"])
    fig_stitching.main()
    assert figure.stat().st_size > 10_000
    assert json.loads(record.read_text())["stitching_check"] == meta["stitching_check"]
    out = capsys.readouterr().out
    assert "stitching check holds (medium)" in out and "data policy: " in out
    assert set(json.loads(record.read_text())["rollouts"]) == {"data policy"}


def test_failure_probe_directions_and_way_out_by_hand(monkeypatch):
    """``scripts/maze_failures.py``: the 90-degree direction bins of a mean force (boundaries on the diagonals) and
    the way out of a cell along the shortest path (medium maze, goal (6, 6))."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import maze_failures

    forces = np.array([[1.0, 0.2], [0.1, 1.0], [-1.0, 0.3], [0.2, -1.0], [-1.0, -1.01], [-1.0, -0.99], [1.0, 0.99]])
    assert maze_failures.direction_names(forces) == ["right", "up", "left", "down", "down", "left", "right"]
    # (2, 5): the goal lies below across a wall; the path leaves left to (2, 4). (5, 4): up to (4, 4).
    # (4, 6): down to (5, 6). (6, 5): right, into the goal cell.
    assert [maze_failures.way_out(MEDIUM, c) for c in [(2, 5), (5, 4), (4, 6), (6, 5), (6, 6)]] == [
        "left", "up", "down", "right", "at the goal"]


def test_malformed_minari_dataset_id_is_bad_input(tmp_path):
    """A --minari-dataset-id without -vN is the user's input (exit 2, naming it); other errors stay errors."""
    args = argparse.Namespace(minari_dataset_id="gralp/maze-no-version", minari_root=None, root=str(tmp_path / "x"))
    with pytest.raises(DataError, match="'gralp/maze-no-version' is not a Minari dataset id"):
        collect._minari_target(args)
    for bad in ("gralp/bad id!-v0", "123", "-v1"):  # not minari's pattern; no version
        args.minari_dataset_id = bad
        with pytest.raises(DataError, match="is not a Minari dataset id"):
            collect._minari_target(args)
    args.minari_dataset_id = None  # not the user's input but a bug upstream: no input error
    with pytest.raises(TypeError):
        collect._minari_target(args)
    args.minari_dataset_id = "gralp/maze-v0"
    assert collect._minari_target(args) == (tmp_path / "x-minari", tmp_path / "x-minari" / "gralp/maze-v0")
