"""scripts/benchmark_tasks.py: which checkpoints are candidates, which one is chosen, which episodes failed."""

import sys
from pathlib import Path

import pandas as pd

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
        parts = [*data.merge, *([data.successes_of] if data.successes_of else [])]
        assert bool(data.collect) + bool(data.merge) + bool(data.successes_of) == 1, name
        assert all(bench.DATASETS[p].task == data.task for p in parts), name
