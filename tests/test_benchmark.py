"""scripts/benchmark_tasks.py: which checkpoints are candidates, which one is chosen, which episodes failed, how
stats are floored."""

import json
import sys
from pathlib import Path

import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import benchmark_tasks as bench  # noqa: E402


def test_gralp_candidates_are_its_stage2_checkpoints_only():
    saved = [375 * k for k in range(1, 9)]
    assert bench.candidates(saved, bench.METHODS["gralp"], 3000) == [1875, 2250, 2625, 3000]
    assert bench.candidates([2000, 500, 1500, 1000], bench.METHODS["act"], 2000) == [500, 1000, 1500, 2000]


def test_choose_takes_the_best_validation_success_and_the_later_step_on_a_tie():
    validation = {500: {"success": 0.35}, 1000: {"success": 0.65}, 1500: {"success": 0.65}, 2000: {"success": 0.5}}
    assert bench.choose(validation) == 1500
    assert bench.choose({750: {"success": 0.0}, 1500: {"success": 0.4}, 2250: {"success": 0.2}}) == 1500


def test_failed_episodes_are_those_never_successful(tmp_path):
    (tmp_path / "data" / "chunk-000").mkdir(parents=True)
    frames = pd.DataFrame({"episode_index": [0, 0, 1, 1, 1, 2, 3], "next.success": [False, True, False, False, False,
                                                                                   True, False]})
    frames.iloc[:4].to_parquet(tmp_path / "data" / "chunk-000" / "file-000.parquet")
    frames.iloc[4:].to_parquet(tmp_path / "data" / "chunk-000" / "file-001.parquet")
    assert bench.failed_episodes(tmp_path) == [1, 3]


def test_every_method_has_a_budget_for_every_task_and_datasets_resolve():
    tasks = {d.task for d in bench.DATASETS.values()}
    for name, method in bench.METHODS.items():
        assert set(method.steps) >= tasks, name
        assert method.steps["Lift"] % method.checkpoints == 0, name
    for name, data in bench.DATASETS.items():
        parts = [*data.merge, *([data.successes_of] if data.successes_of else []),
                 *([data.stats_floor_of[0]] if data.stats_floor_of else [])]
        assert bool(data.collect) + bool(data.merge) + bool(data.successes_of) + bool(data.stats_floor_of) == 1, name
        assert all(bench.DATASETS[p].task == data.task for p in parts), name


def test_floor_stats_copies_the_dataset_with_state_std_and_range_floored(tmp_path):
    source = tmp_path / "source"
    (source / "meta").mkdir(parents=True)
    (source / "data").mkdir()
    (source / "data" / "frames.parquet").write_bytes(b"frames")
    stats = {"observation.state": {"mean": [0.5, 1.0], "std": [1e-4, 0.5], "min": [0.499, 0.0], "max": [0.501, 2.0]},
             "observation.environment_state": {"mean": [0.0], "std": [0.002], "min": [-0.004], "max": [0.004]},
             "action": {"mean": [0.0], "std": [1e-4], "min": [-1e-3], "max": [1e-3]}}
    (source / "meta" / "stats.json").write_text(json.dumps(stats))
    bench.floor_stats(source, tmp_path / "floored", 0.01)
    out = json.loads((tmp_path / "floored" / "meta" / "stats.json").read_text())
    assert out["observation.state"]["std"] == [0.01, 0.5]
    assert out["observation.state"]["mean"] == [0.5, 1.0]
    # min/max about their midpoint: 0.5 +- 0.01 (was +- 0.001); [0, 2] keeps its half-range 1
    assert out["observation.state"]["min"] == pytest.approx([0.49, 0.0])
    assert out["observation.state"]["max"] == pytest.approx([0.51, 2.0])
    assert out["observation.environment_state"]["std"] == [0.01]
    assert out["observation.environment_state"]["min"] == pytest.approx([-0.01])
    assert out["action"] == stats["action"]  # actions untouched
    assert (tmp_path / "floored" / "data" / "frames.parquet").read_bytes() == b"frames"
    assert json.loads((source / "meta" / "stats.json").read_text()) == stats  # the source is not modified
    assert not (tmp_path / "floored.tmp").exists()
