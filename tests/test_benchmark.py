"""scripts/benchmark_tasks.py: which checkpoints are candidates, which one is chosen, which episodes failed, how
stats are floored, how a run resumes, continues a shorter run and holds its work folder."""

import argparse
import json
import math
import os
import re
import sys
import time
from pathlib import Path
from types import SimpleNamespace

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
        # a preset for one task (gralp_s1long_n8: PickPlaceCan) names it; every other method covers every task
        assert set(method.steps) >= tasks or len(method.steps) == 1, name
        assert set(method.steps) <= tasks, name
        assert all(steps % method.checkpoints == 0 for steps in method.steps.values()), name
    for name, data in bench.DATASETS.items():
        parts = [*data.merge, *([data.successes_of] if data.successes_of else []),
                 *([data.stats_floor_of[0]] if data.stats_floor_of else [])]
        assert bool(data.collect) + bool(data.merge) + bool(data.successes_of) + bool(data.stats_floor_of) == 1, name
        assert all(bench.DATASETS[p].task == data.task for p in parts), name


def test_the_pickplacecan_preset_trains_5000_plus_2500_steps_and_chooses_among_its_stage2_checkpoints():
    method = bench.METHODS["gralp_s1long_n8"]
    flags = method.train_flags(method.steps["PickPlaceCan"])
    assert flags == ["--policy.type=gralp", "--policy.stage1_steps=5000", "--policy.stage2_steps=2500",
                     "--policy.n_action_steps=8", "--policy.reward_from=success"]
    saved = [625 * k for k in range(1, 13)]
    assert bench.candidates(saved, method, 7500) == [5625, 6250, 6875, 7500]


def test_a_method_without_a_budget_for_a_task_is_refused_before_any_run(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(bench, "run_one", lambda args, data, method, seed: ran.append((data, method, seed)))
    argv = ["benchmark_tasks.py", "--results", str(tmp_path / "results"), "--work", str(tmp_path / "w"), "run",
            "--data", "can-mixed-success-floor", "lift-clean", "--method", "gralp_s1long_n8", "--seeds", "0"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit, match="gralp_s1long_n8 has no step budget for Lift .dataset lift-clean."):
        bench.main()
    assert ran == []  # the PickPlaceCan run before it did not start either
    monkeypatch.setattr(sys, "argv", [*argv, "--steps", "300"])  # an explicit budget is the user's choice
    bench.main()
    assert ran == [("can-mixed-success-floor", "gralp_s1long_n8", 0), ("lift-clean", "gralp_s1long_n8", 0)]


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


# lerobot-train's log lines (LeRobot 0.6.1's MetricsTracker format), GRALP's with its stage metric
LOG = "\n".join([
    "INFO ot_train.py:447 num_learnable_params=4874539 (5M)",
    "INFO ot_train.py:641 step:10 smpl:640 ep:5 epch:0.05 loss:1.500 grdn:2.9 lr:3.0e-04 updt_s:0.500 "
    "data_s:2.000 smp/s:26 diffusion_loss:1.4 kl:0.6 stage:1.000",
    "INFO ot_train.py:641 step:20 smpl:1K ep:9 epch:0.1 loss:1.200 grdn:2.1 lr:3.0e-04 updt_s:0.200 "
    "data_s:0.800 smp/s:64 diffusion_loss:1.1 kl:0.5 stage:1.000",
    "INFO ot_train.py:641 step:30 smpl:2K ep:14 epch:0.15 loss:1.000 grdn:2.0 lr:3.0e-04 updt_s:0.400 "
    "data_s:1.200 smp/s:40 diffusion_loss:0.9 kl:0.4 stage:1.000",
    "INFO ot_train.py:641 step:40 smpl:3K ep:18 epch:0.2 loss:9.000 grdn:90 lr:3.0e-04 updt_s:0.300 "
    "data_s:0.700 smp/s:64 diffusion_loss:0.0 kl:0.0 stage:1.500 td_loss:0.4",
    "INFO ot_train.py:641 step:1K smpl:3K ep:23 epch:0.25 loss:8.000 grdn:80 lr:3.0e-04 updt_s:0.250 "
    "data_s:0.750 smp/s:64 diffusion_loss:0.0 kl:0.0 stage:2.000 td_loss:0.3 planner_loss:7.5",
])


def test_training_throughput_takes_medians_after_the_warmup_window_per_stage():
    import benchmark_training as bt

    windows, params = bt.parse_log(LOG)
    assert params == 4874539 and [w["stage"] for w in windows] == [1.0, 1.0, 1.0, 1.5, 2.0]
    stage1, stage2 = bt.summarize(windows, batch_size=64)
    # stage 1: the windows at steps 20 and 30 (the first is warm-up); the straddling window is in neither stage
    assert stage1["stage"] == 1 and stage1["windows"] == 2
    assert stage1["smp_s"] == pytest.approx(52.0) and stage1["updt_s"] == pytest.approx(0.3)
    assert stage1["data_s"] == pytest.approx(1.0)
    assert stage1["update_alone_smp_s"] == pytest.approx(64 / 0.3)
    assert stage1["loading_alone_smp_s"] == pytest.approx(64.0)
    assert stage2["stage"] == 2 and stage2["windows"] == 1 and stage2["updt_s"] == pytest.approx(0.25)
    act = bt.summarize(bt.parse_log(LOG.replace(" stage:1.000", "").replace(" stage:1.500", "")
                                    .replace(" stage:2.000", ""))[0], batch_size=64)
    assert len(act) == 1 and act[0]["stage"] is None and act[0]["windows"] == 4


def test_ddp_curves_count_steps_and_compare_log_losses_within_a_stage():
    import math

    import fig_ddp_loss as ddp

    windows = ddp.parse(LOG, log_freq=10)
    assert [w["step"] for w in windows] == [10, 20, 30, 40, 50]  # "1K" is the 5th window, step 50
    assert windows[4]["planner_loss"] == 7.5 and windows[0]["loss"] == 1.5
    other = [{**w, "loss": w["loss"] * (2.0 if w["step"] == 20 else 1.0)} for w in windows]
    a, b = {"windows": windows}, {"windows": other}
    # stage 1 windows at steps 10, 20, 30: |log ratio| 0, log 2, 0 -> median 0; with two doubled, log 2
    assert ddp.distance(a, b, stage=1) == 0.0
    other[2]["loss"] *= 2.0
    assert ddp.distance(a, b, stage=1) == pytest.approx(math.log(2.0))
    assert ddp.distance(a, b, stage=2) == 0.0


def test_ddp_distance_of_losses_that_go_negative_is_their_absolute_difference():
    import math

    import fig_ddp_loss as ddp

    windows = ddp.parse(LOG, log_freq=10)
    a = {"windows": [{**w, "planner_loss": -2.0} for w in windows if w.get("stage") == 2.0]}
    b = {"windows": [{**w, "planner_loss": -3.5} for w in windows if w.get("stage") == 2.0]}
    assert ddp.distance(a, b, stage=2, key="planner_loss", log=False) == pytest.approx(1.5)
    assert math.isnan(ddp.distance(a, b, stage=2, key="planner_loss", log=True))  # no log of a negative loss


def test_ddp_log_ratios_skip_values_the_log_rounds_away():
    import fig_ddp_loss as ddp

    windows = [{"step": 10 * (i + 1), "stage": 2.0, "td_loss": v} for i, v in enumerate([0.05, 0.002, 0.02])]
    other = [{**w, "td_loss": {0.05: 0.1, 0.002: 0.001, 0.02: 0.004}[w["td_loss"]]} for w in windows]
    # only the first window has both values above 10x the log's 3-decimal resolution: |log(0.05 / 0.1)|
    assert ddp.distance({"windows": windows}, {"windows": other}, 2, "td_loss") == pytest.approx(0.6931, abs=1e-4)
    assert len(ddp.differences({"windows": windows}, {"windows": other}, 2, "td_loss")) == 1


def test_gralp_uncapped_reruns_the_settings_of_records_made_before_the_defaults_flip():
    """The renamed records (made as ``--method gralp`` before 2026-12-18) must be rerun by the method named in their
    note: its flags parsed as lerobot-train parses them give the old settings, ``gralp`` the new defaults."""
    import draccus

    from lerobot_gralp.configuration_gralp import GralpConfig

    def parsed(name: str) -> GralpConfig:
        policy_flags = [f.replace("--policy.", "--") for f in bench.METHODS[name].train_flags(3000)
                        if f.startswith("--policy.")]
        return draccus.parse(GralpConfig, args=policy_flags)

    old, new = parsed("gralp_uncapped"), parsed("gralp")
    assert (old.zforce_max_norm, old.decode_starts, old.n_action_steps) == (None, 1, 8)
    assert (new.zforce_max_norm, new.decode_starts, new.n_action_steps) == (2.0, 32, 4)
    floor0 = parsed("gralp_floor0")
    assert (floor0.zforce_max_norm, floor0.decode_starts, floor0.state_std_floor) == (None, 1, 0.0)


def test_results_figure_reads_bench_and_in_process_records_by_dataset_and_method(tmp_path):
    import results_figure

    bench_dir, sweep_dir = tmp_path / "bench_can-clean", tmp_path / "test_can"
    bench_dir.mkdir()
    sweep_dir.mkdir()
    rows = [{"variant": "bc_raw", "seed": 0, "eval_split": "test", "success": 0.92},
            {"variant": "bc_raw", "seed": 0, "eval_split": "validation", "success": 0.5}]  # validation: not plotted
    (bench_dir / "bc_raw__seed0.json").write_text(json.dumps({"data": "can-clean", "rows": rows}))
    for seed, success in ((0, 0.96), (1, 0.90)):
        rows = [{"variant": "defaults", "seed": seed, "eval_split": "test", "success": success},
                {"variant": "defaults+n8", "seed": seed, "eval_split": "test", "success": 0.5}]
        (sweep_dir / f"defaults__seed{seed}.json").write_text(json.dumps({"repo_id": "local/can-clean", "rows": rows}))
    (sweep_dir / "figure.json").write_text(json.dumps({"policy": "gralp"}))  # a record without rows is skipped
    assert results_figure.load([bench_dir, sweep_dir]) == {
        "can-clean": {"bc_raw": [92.0], "gralp in-process": [96.0, 90.0],
                      "gralp in-process (defaults+n8)": [50.0, 50.0]}}


def test_records_name_the_commit_a_run_started_from_and_whether_its_code_was_edited(tmp_path):
    import subprocess

    from sweep import git_commit

    def git(*args):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                              capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "run.py").write_text("a = 1\n")
    (tmp_path / "results.json").write_text("{}")
    git("add", ".")
    git("commit", "-qm", "first")
    first = git("rev-parse", "--short", "HEAD")
    git_commit.cache_clear()
    assert git_commit(tmp_path) == first
    (tmp_path / "results.json").write_text('{"rows": []}')  # a record written is not an edit of the code
    (tmp_path / "scripts" / "run.py").write_text("a = 2\n")
    git("commit", "-qam", "second")  # committed while the run goes on: its records keep the commit it started from
    assert git_commit(tmp_path) == first
    git_commit.cache_clear()
    (tmp_path / "results.json").write_text('{"rows": [1]}')
    assert git_commit(tmp_path) == git("rev-parse", "--short", "HEAD")  # records written are not code edited
    git_commit.cache_clear()
    (tmp_path / "scripts" / "run.py").write_text("a = 3\n")
    assert git_commit(tmp_path) == git("rev-parse", "--short", "HEAD") + "-dirty"
    git_commit.cache_clear()
    git("checkout", "--", "scripts/run.py")
    (tmp_path / "scripts" / "new_helper.py").write_text("b = 1\n")  # a module not yet committed is code too
    assert git_commit(tmp_path) == git("rev-parse", "--short", "HEAD") + "-dirty"
    git_commit.cache_clear()
    (tmp_path / ".gitignore").write_text("__pycache__/\n")
    (tmp_path / "scripts" / "new_helper.py").unlink()
    (tmp_path / "scripts" / "__pycache__").mkdir()
    (tmp_path / "scripts" / "__pycache__" / "run.pyc").write_bytes(b"\0")  # ignored files are not
    assert git_commit(tmp_path) == git("rev-parse", "--short", "HEAD")
    git_commit.cache_clear()


def test_an_interrupted_training_resumes_from_its_last_checkpoint_and_counts_each_piece_once(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(bench, "sh", lambda cmd, log=None: calls.append((cmd, log.name)) or 30.0)
    train_cmd = ["lerobot-train", "--steps=800", "--output_dir=x"]
    work = tmp_path / "seed0"
    (work / "train" / "stale").mkdir(parents=True)  # an attempt killed before its first checkpoint is cleared
    assert bench.train(train_cmd, work) == 30.0
    assert calls == [(train_cmd, "train.log")] and not (work / "train").exists()
    assert (work / "train_seconds").read_text() == "30.0" and not (work / "train_started").exists()
    assert bench.train(train_cmd, work) == 30.0 and len(calls) == 1  # finished: not trained again

    # killed after its checkpoint at step 400, written 100 s into its second piece and 1000 s ago (a first piece
    # ran 50 s): the piece counts up to its checkpoint, not up to now
    work = tmp_path / "seed1"
    state = work / "train" / "checkpoints" / "000400" / "training_state"
    state.mkdir(parents=True)
    (state / "training_step.json").write_text('{"step": 400}')
    written = time.time() - 1000
    os.utime(state / "training_step.json", (written, written))
    (work / "train" / "checkpoints" / "last").symlink_to("000400")
    (work / "train_pieces").write_text("50.0")
    (work / "train_started").write_text(f"{written - 100:.1f}")
    seen = {}

    def killed_again(cmd, log=None):  # what a second kill during this piece would leave for the next run
        seen["pieces"] = (work / "train_pieces").read_text()
        seen["started"] = float((work / "train_started").read_text())
        calls.append((cmd, log.name))
        return 30.0

    monkeypatch.setattr(bench, "sh", killed_again)
    assert bench.train(train_cmd, work) == pytest.approx(50 + 100 + 30, abs=0.2)
    assert seen["pieces"] == "50.0 100.0" and seen["started"] == pytest.approx(time.time(), abs=60)
    config = work / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    assert calls[-1] == (["lerobot-train", "--resume=true", f"--config_path={config}", "--steps=800",
                          f"--output_dir={work / 'train'}"], "train.resume2.log")
    assert state.exists()  # the checkpoints it resumes from are kept

    # a run whose start was not recorded (begun before the record existed) resumes too, its seconds unknown
    work = tmp_path / "seed2"
    state = work / "train" / "checkpoints" / "000400" / "training_state"
    state.mkdir(parents=True)
    (state / "training_step.json").write_text('{"step": 400}')
    (work / "train" / "checkpoints" / "last").symlink_to("000400")
    assert math.isnan(bench.train(train_cmd, work))
    assert calls[-1][0][1] == "--resume=true" and state.exists()


def test_a_second_run_on_a_work_folder_in_use_stops_with_its_name_and_the_lock_is_released_on_leaving(tmp_path):
    work = tmp_path / "lift-clean" / "act" / "seed0"
    with bench.work_lock(work):
        with pytest.raises(SystemExit, match=re.escape(f"{work} is in use by another")):
            with bench.work_lock(work):  # a second open file description: what a second process would hold
                pass
    with bench.work_lock(work):  # released on leaving
        pass


def test_run_one_holds_the_lock_from_the_data_to_the_record_and_then_releases_it(tmp_path, monkeypatch):
    work = tmp_path / "work" / "lift-clean" / "act" / "seed0"
    held = []

    def in_use():  # what a second run would find at this point
        try:
            with bench.work_lock(work):
                return False
        except SystemExit:
            return True

    def train(cmd, folder):
        held.append(("train", in_use()))
        (folder / "train" / "checkpoints" / "002000").mkdir(parents=True)
        return 1.0

    def evaluate(args, ckpt, task, first_seed, episodes, out, videos=False):
        held.append((out.name, in_use()))
        return {"success": 0.5, "successes": [True, False], "seeds": [first_seed, first_seed + 1], "eval_s": 1.0}

    def write_record(path, *a, **k):
        held.append(("record", in_use()))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("{}")

    monkeypatch.setattr(bench, "build_data", lambda args, name: held.append(("data", in_use())) or tmp_path)
    for name, fn in (("train", train), ("evaluate", evaluate), ("write_record", write_record)):
        monkeypatch.setattr(bench, name, fn)
    args = argparse.Namespace(results=str(tmp_path / "results"), work=str(tmp_path / "work"), steps=None,
                              val_episodes=2, test_episodes=2, videos=False, keep_checkpoints=False)
    record = bench.run_one(args, "lift-clean", "act", 0)
    assert held == [("data", True), ("train", True), ("val_2000", True), ("test", True), ("record", True)]
    assert record.exists() and not in_use()


def test_run_one_takes_the_lock_before_it_builds_or_trains_and_skips_a_record_written_meanwhile(tmp_path,
                                                                                                  monkeypatch):
    monkeypatch.setattr(bench, "build_data", lambda args, name: pytest.fail("built data under another run's lock"))
    monkeypatch.setattr(bench, "train", lambda cmd, work: pytest.fail("trained in a folder another run holds"))
    args = argparse.Namespace(results=str(tmp_path / "results"), work=str(tmp_path / "work"), steps=None)
    work = tmp_path / "work" / "lift-clean" / "act" / "seed0"
    with bench.work_lock(work):
        with pytest.raises(SystemExit, match="is in use by another"):
            bench.run_one(args, "lift-clean", "act", 0)

    record = tmp_path / "results" / "bench_lift-clean" / "act__seed0.json"
    real_lock = bench.work_lock

    def lock_then_record(folder):  # the run holding the lock finishes its record while this one waits for it
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text("{}")
        return real_lock(folder)

    monkeypatch.setattr(bench, "work_lock", lock_then_record)
    assert bench.run_one(args, "lift-clean", "act", 0) == record


def test_a_run_whose_folder_is_held_is_skipped_the_rest_run_and_the_command_then_fails_naming_it(tmp_path, monkeypatch):
    ran = []

    def run_one(args, data, method, seed):
        if seed == 1:
            with bench.work_lock(tmp_path / "held"), bench.work_lock(tmp_path / "held"):  # as a second process finds it
                pass
        ran.append(seed)

    monkeypatch.setattr(bench, "run_one", run_one)
    monkeypatch.setattr(sys, "argv", ["benchmark_tasks.py", "--work", str(tmp_path), "run", "--data", "lift-clean",
                                      "--method", "act", "--seeds", "0", "1", "2"])
    with pytest.raises(SystemExit, match="held by another .*: lift-clean act seed 1; run this again") as stop:
        bench.main()
    assert ran == [0, 2] and stop.value.code != 0

    def run_one(args, data, method, seed):  # a run that fails (lerobot-train's exit) is not taken for one held
        ran.append(seed)
        raise SystemExit("error: lerobot-train failed")

    monkeypatch.setattr(bench, "run_one", run_one)
    with pytest.raises(SystemExit, match="lerobot-train failed"):
        bench.main()
    assert ran == [0, 2, 0]


def write_frames(root: Path, episodes: list[dict]) -> None:
    rows = []
    for e, ep in enumerate(episodes):
        for f, (r, d, s) in enumerate(zip(ep["reward"], ep["done"], ep["success"], strict=True)):
            rows.append({"episode_index": e, "frame_index": f, "next.reward": float(r), "next.done": bool(d),
                         "next.success": bool(s), "observation.state": [0.0]})
    (root / "data" / "chunk-000").mkdir(parents=True)
    pd.DataFrame(rows).to_parquet(root / "data" / "chunk-000" / "file-000.parquet")


def test_rewards_derived_from_success_must_equal_the_stored_ones(tmp_path):
    ok = [{"reward": [0, 0, 1], "done": [0, 0, 1], "success": [0, 0, 1]},   # ends in its success
          {"reward": [0, 0], "done": [0, 0], "success": [0, 0]}]           # a time-out
    write_frames(tmp_path / "ok", ok)
    bench.check_rewards_derivable(tmp_path / "ok")
    for name, bad, message in [
        ("dense", {"reward": [0.5, 0, 1], "done": [0, 0, 1], "success": [0, 0, 1]},
         "episode 1: .*: next.reward 0.5 on frame 0 .expected 0.$"),
        ("scaled", {"reward": [0, 0, 2], "done": [0, 0, 1], "success": [0, 0, 1]},
         "episode 1: .*: next.reward 2 on frame 2 .expected 1.$"),
        ("late", {"reward": [0, 1, 0], "done": [0, 0, 0], "success": [0, 1, 0]},
         "episode 1: .*: next.reward 1 on frame 1 .expected 0.; next.success on frame 1 before the last$"),
        ("early_done", {"reward": [0, 0, 0], "done": [1, 0, 0], "success": [0, 0, 0]},
         "episode 1: .*: next.done on frame 0 before the last$"),
        ("undone", {"reward": [0, 0, 1], "done": [0, 0, 0], "success": [0, 0, 1]},
         "episode 1: .*: the last frame has next.done False but next.success True$")]:
        write_frames(tmp_path / name, [ok[0], bad])
        with pytest.raises(SystemExit, match=message):
            bench.check_rewards_derivable(tmp_path / name)


def test_the_pickplacecan_preset_checks_its_dataset_before_training(tmp_path, monkeypatch):
    checked, trained = [], []
    monkeypatch.setattr(bench, "build_data", lambda args, data: tmp_path / data)
    monkeypatch.setattr(bench, "check_rewards_derivable", lambda root: checked.append(root) or sys.exit("bad data"))
    monkeypatch.setattr(bench, "train", lambda cmd, work: trained.append(cmd))
    args = SimpleNamespace(results=str(tmp_path / "results"), work=str(tmp_path / "w"), steps=None)
    with pytest.raises(SystemExit, match="bad data"):
        bench.run_one(args, "can-mixed", "gralp_s1long_n8", 0)
    assert checked == [tmp_path / "can-mixed"] and trained == []


def test_a_method_that_continues_another_extends_it_with_the_same_flags_and_spacing_and_no_lr_schedule():
    import lerobot.policies  # noqa: F401  (registers LeRobot's policy configs)
    from lerobot.configs.policies import PreTrainedConfig

    continuing = {name: m for name, m in bench.METHODS.items() if m.continues}
    assert "act_long" in continuing
    for name, method in continuing.items():
        base = bench.METHODS[method.continues]
        assert method.flags == base.flags, name
        for task, steps in method.steps.items():
            assert steps > base.steps[task] and steps // method.checkpoints == base.steps[task] // base.checkpoints
        # exact only where the training does not depend on --steps: no learning-rate schedule over the run
        policy_type = next(f.split("=", 1)[1] for f in method.flags if f.startswith("--policy.type="))
        assert PreTrainedConfig.get_choice_class(policy_type)().get_scheduler_preset() is None, name


def _finished_act_run(tmp_path, chosen: int = 3200, train_command: str | None = None,
                      val_episodes: int = 2) -> tuple[Path, Path]:
    """A finished ``act`` run on can-clean-floor seed 0 as run_one leaves it: the record, and the training folder
    with only the chosen checkpoint and ``last`` -> step 3200 (dangling unless 3200 was chosen)."""
    results, work = tmp_path / "results", tmp_path / "work"
    base_work = work / "can-clean-floor" / "act" / "seed0"
    if train_command is None:
        cmd = bench.train_command("can-clean-floor", bench.METHODS["act"], 0, 3200, tmp_path / "can-clean-floor",
                                  base_work)
        train_command = " ".join(cmd[1:])
    seeds = [100000, 100000 + val_episodes - 1]
    validation = {str(step): {"success": success, "seeds": seeds}
                  for step, success in ((800, 0.05), (1600, 0.15), (2400, 0.45), (3200, 0.65))}
    record = results / "bench_can-clean-floor" / "act__seed0.json"
    record.parent.mkdir(parents=True)
    record.write_text(json.dumps({"train_command": train_command, "rows": [
        {"steps": 3200, "train_s": 3000.0, "chosen_step": float(chosen), "validation": validation}]}))
    checkpoints = base_work / "train" / "checkpoints"
    state = checkpoints / f"{chosen:06d}" / "training_state"
    state.mkdir(parents=True)
    (state / "training_step.json").write_text(json.dumps({"step": chosen}))
    (checkpoints / f"{chosen:06d}" / "pretrained_model").mkdir()
    (checkpoints / "last").symlink_to("003200")
    return results, work


def _run_act_long(tmp_path, monkeypatch, results, work, kill_training=False):
    calls, evaluated, rows = [], [], []

    def sh(cmd, log=None):  # lerobot-train: writes the new checkpoints every 800 steps up to 6400
        calls.append(cmd)
        if kill_training:
            raise KeyboardInterrupt("killed")
        checkpoints = work / "can-clean-floor" / "act_long" / "seed0" / "train" / "checkpoints"
        start = 800 if cmd[1] != "--resume=true" else 4000
        for step in range(start, 6401, 800):
            (checkpoints / f"{step:06d}" / "pretrained_model").mkdir(parents=True, exist_ok=True)
        return 500.0

    def evaluate(args, ckpt, task, first_seed, episodes, out, videos=False):
        step = int(ckpt.parent.name)
        evaluated.append((out.name, step))
        success = {4000: 0.7, 4800: 0.9, 5600: 0.8, 6400: 0.85}.get(step, 0.0) if out.name != "test" else 0.8
        return {"success": success, "successes": [], "seeds": [], "eval_s": 1.0}

    monkeypatch.setattr(bench, "build_data", lambda args, name: tmp_path / name)
    monkeypatch.setattr(bench, "sh", sh)
    monkeypatch.setattr(bench, "evaluate", evaluate)
    monkeypatch.setattr(bench, "write_record", lambda path, script, data, row, **k: rows.append(row))
    args = argparse.Namespace(results=str(results), work=str(work), steps=None, val_episodes=2, test_episodes=2,
                              videos=False, keep_checkpoints=False)
    bench.run_one(args, "can-clean-floor", "act_long", 0)
    return calls, evaluated, rows[0]


def test_act_long_continues_acts_finished_run_and_evaluates_only_its_new_checkpoints(tmp_path, monkeypatch):
    results, work = _finished_act_run(tmp_path)
    long_work = work / "can-clean-floor" / "act_long" / "seed0"
    (long_work / "train.partial" / "junk").mkdir(parents=True)  # a copy killed midway is made again
    calls, evaluated, row = _run_act_long(tmp_path, monkeypatch, results, work)
    config = long_work / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    # one lerobot-train call: the copied run resumed to the longer budget (CLI flags override its config)
    assert calls == [[calls[0][0], "--resume=true", f"--config_path={config}", "--steps=6400", "--save_freq=800",
                      f"--output_dir={long_work / 'train'}"]]
    assert evaluated == [("val_4000", 4000), ("val_4800", 4800), ("val_5600", 5600), ("val_6400", 6400),
                         ("test", 4800)]
    assert sorted(row["validation"], key=int) == [str(s) for s in range(800, 6401, 800)]
    assert row["validation"]["2400"]["success"] == 0.45 and row["chosen_step"] == 4800
    assert row["validation_taken_over"] == [800, 1600, 2400, 3200]
    assert row["continued_from"] == str(results / "bench_can-clean-floor" / "act__seed0.json")
    assert row["train_s"] == pytest.approx(3000.0 + 500.0, abs=0.2)  # the shorter run's seconds, then the new piece
    # LeRobot's ``last`` stays a link (it replaces the link at every checkpoint; a copied folder would not do)
    assert (long_work / "train" / "checkpoints" / "last").is_symlink() and not (long_work / "train.partial").exists()
    assert sorted(p.name for p in (long_work / "train" / "checkpoints").iterdir()) == ["004800", "last"]
    assert (work / "can-clean-floor" / "act" / "seed0" / "train" / "checkpoints" / "003200").exists()  # copied


def test_act_long_killed_after_the_copy_resumes_with_the_taken_over_validation(tmp_path, monkeypatch):
    results, work = _finished_act_run(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        _run_act_long(tmp_path, monkeypatch, results, work, kill_training=True)
    calls, evaluated, row = _run_act_long(tmp_path, monkeypatch, results, work)
    assert calls[0][1] == "--resume=true" and [name for name, _ in evaluated].count("val_3200") == 0
    assert row["validation_taken_over"] == [800, 1600, 2400, 3200] and "continued_from" in row
    assert row["train_s"] == pytest.approx(3000.0 + 500.0, abs=0.2)


@pytest.mark.parametrize("base", [
    {"chosen": 2400},  # act chose 2400: 3200, where it ended, is gone
    {"train_command": "--policy.type=act --policy.chunk_size=50"},  # act trained with other flags
    {"val_episodes": 20},  # act's checkpoints were validated on 20 episodes, this run validates on 2
    {"record": False},  # act's training folder is there, its record is not (it has not finished)
])
def test_act_long_trains_from_scratch_when_acts_run_cannot_be_continued(tmp_path, monkeypatch, base):
    keep_record = base.pop("record", True)
    results, work = _finished_act_run(tmp_path, **base)
    if not keep_record:
        (results / "bench_can-clean-floor" / "act__seed0.json").unlink()
    calls, evaluated, row = _run_act_long(tmp_path, monkeypatch, results, work)
    assert len(calls) == 1 and calls[0][1] != "--resume=true" and "--steps=6400" in calls[0]
    assert [step for name, step in evaluated if name != "test"] == list(range(800, 6401, 800))
    assert "continued_from" not in row and row["train_s"] == 500.0


def test_act_long_waits_for_an_act_run_that_holds_its_folder(tmp_path, monkeypatch):
    results, work = _finished_act_run(tmp_path)
    with bench.work_lock(work / "can-clean-floor" / "act" / "seed0"):
        with pytest.raises(bench.WorkInUse):
            _run_act_long(tmp_path, monkeypatch, results, work)


def test_gralp_pointmaze_runs_the_stitching_preset_with_its_stage_budgets(tmp_path, monkeypatch):
    """``--method gralp_pointmaze`` is the shipped preset as a user runs it: its lerobot-train command, parsed by
    LeRobot's own parser, gives the yaml's policy (V's expectile 0.9 on the quickstart's sizes, the defaults
    elsewhere) with each stage's steps from the budget and the benchmark's seed, workers and checkpoints over the
    yaml's. A budget of 3000 (not the yaml's 2000 + 2000) shows that the flags win."""
    from lerobot.configs import parser
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_gralp  # noqa: F401  (registers the policy type the yaml names)

    method = bench.METHODS["gralp_pointmaze"]
    assert set(method.steps) == {"PointMazeMedium"} and method.steps["PointMazeMedium"] == 4000

    @parser.wrap()
    def parse(cfg: TrainPipelineConfig) -> TrainPipelineConfig:
        return cfg

    monkeypatch.chdir(bench.REPO)  # the yaml's path is relative to the repository, as lerobot-train runs it
    cmd = bench.train_command("maze-medium", method, 7, 3000, tmp_path / "maze-medium", tmp_path / "work")
    monkeypatch.setattr(sys, "argv", ["lerobot-train", *cmd[1:]])
    cfg = parse()
    policy = cfg.policy
    assert type(policy).__name__ == "GralpConfig"
    assert (policy.expectile, policy.horizon, policy.planner_context) == (0.9, 8, 2)
    assert (policy.stage1_steps, policy.stage2_steps, cfg.steps) == (1500, 1500, 3000)
    assert (cfg.seed, cfg.num_workers, cfg.save_freq, cfg.batch_size) == (7, 1, 3000 // 8, 64)
    assert (policy.zforce_max_norm, policy.decode_starts, policy.n_action_steps) == (2.0, 32, 4)  # the defaults
