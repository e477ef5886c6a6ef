"""scripts/sweep.py: a saved model is whole or absent, a model folder has one writer, and a run whose folder
another sweep holds is skipped without stopping the rest."""

import argparse
import json
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import sweep  # noqa: E402

from lerobot_gralp.data.writer import TargetExistsError  # noqa: E402


class Part:
    """Stands in for the policy and its processors: ``save_pretrained`` writes one file named after it."""

    def __init__(self, name, text="new", fail=False):
        from lerobot.policies.factory import make_policy_config

        self.name, self.text, self.fail = name, text, fail
        self.config = make_policy_config("gralp", device="cpu", push_to_hub=False)

    def save_pretrained(self, folder):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / self.name).write_text(self.text)
        if self.fail:
            raise KeyboardInterrupt  # a kill midway through the save


ARGS = argparse.Namespace(repo_id="local/can", root="data", eval_split=0.1, batch_size=8)


def save(out, text="new", fail=None):
    with sweep.model_lock(out):
        sweep.save_run(out, Part("model", text), Part("pre", text, fail == "pre"), Part("post", text), ARGS, 0, [0])


def listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_save_is_whole_or_absent_and_a_rerun_replaces_the_model_only_once_the_new_one_is_complete(tmp_path):
    out = tmp_path / "models" / "defaults" / "seed0"
    with pytest.raises(KeyboardInterrupt):
        save(out, fail="pre")
    assert listing(out.parent) == [".seed0.lock"]  # nothing at out, no temp folder

    save(out, "old")
    assert listing(out) == ["model", "post", "pre", "train_config.json"]
    assert json.loads((out / "train_config.json").read_text())["output_dir"] == str(out)
    with pytest.raises(KeyboardInterrupt):
        save(out, fail="pre")  # an interrupted rerun leaves the earlier model as it was
    assert (out / "model").read_text() == "old" and listing(out.parent) == [".seed0.lock", "seed0"]
    save(out, "new")
    assert (out / "model").read_text() == "new" and listing(out.parent) == [".seed0.lock", "seed0"]


def test_a_failed_swap_puts_the_old_model_back_and_a_kill_between_the_renames_is_recovered(tmp_path, monkeypatch):
    out = tmp_path / "defaults" / "seed0"
    save(out, "old")
    real_replace = os.replace

    def replace(src, dst):
        if ".partial-" in str(src):
            raise OSError("disk full")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="disk full"):
        save(out, "new")
    monkeypatch.setattr(os, "replace", real_replace)
    assert (out / "model").read_text() == "old" and listing(tmp_path / "defaults") == [".seed0.lock", "seed0"]

    # what a SIGKILL between the two renames leaves: the old model aside, the new one complete in its temp folder
    real_replace(out, out.parent / ".seed0.old-123")
    (out.parent / ".seed0.partial-456").mkdir()
    with sweep.model_lock(out):  # the next run finds them under the lock: the dead writer's
        pass
    assert (out / "model").read_text() == "old" and listing(out.parent) == [".seed0.lock", "seed0"]


def test_a_link_at_the_model_path_is_refused_and_left_as_it_was(tmp_path):
    target = tmp_path / "elsewhere"
    save(target, "old")
    out = tmp_path / "defaults" / "seed0"
    out.parent.mkdir()
    out.symlink_to(target)
    with pytest.raises(TargetExistsError, match="seed0' is a symbolic link"):
        save(out, "new")
    assert out.is_symlink() and (target / "model").read_text() == "old"
    assert listing(out.parent) == [".seed0.lock", "seed0"]  # no temp folder, no old copy aside
    assert sweep.linked_models(tmp_path, ["defaults", "other"], [1, 0]) == [out]  # what main refuses up front


def test_a_model_folder_has_one_writer_at_a_time(tmp_path):
    out = tmp_path / "defaults" / "seed0"
    with sweep.model_lock(out), pytest.raises(TargetExistsError, match="writing a model to .*seed0"):
        with sweep.model_lock(out):  # a second open file description: what a second process would hold
            pass
    with sweep.model_lock(out):  # released on leaving
        pass


def test_a_run_whose_save_folder_is_held_is_skipped_before_training_and_the_sweep_then_fails_naming_it(
        tmp_path, monkeypatch):
    import lerobot.datasets

    class Meta:
        episodes, total_frames, total_episodes = {"tasks": [["lift"]] * 10}, 100, 10

    trained = []

    def run_variant(name, overrides, seed, args, meta, cache, split):
        with pytest.raises(TargetExistsError):  # the run holds its model folder while it trains and saves
            with sweep.model_lock(tmp_path / "models" / name / f"seed{seed}"):
                pass
        trained.append(seed)
        return [{"variant": name, "seed": seed, "success": 1.0}]

    monkeypatch.setattr(lerobot.datasets, "LeRobotDatasetMetadata", lambda repo_id, root: Meta())
    monkeypatch.setattr(sweep, "run_variant", run_variant)
    monkeypatch.setattr(sweep, "print_table", lambda rows: None)
    monkeypatch.setattr(sys, "argv", ["sweep.py", "--repo-id", "local/lift", "--root", str(tmp_path), "--variant",
                                      "defaults={}", "--seeds", "0", "1", "2", "--save", str(tmp_path / "models"),
                                      "--results", str(tmp_path / "results")])
    with sweep.model_lock(tmp_path / "models" / "defaults" / "seed1"):  # another sweep is on seed 1
        with pytest.raises(SystemExit, match="held by another process: defaults seed 1; run this again"):
            sweep.main()
    assert trained == [0, 2]
    assert listing(tmp_path / "results") == ["defaults__seed0.json", "defaults__seed2.json"]


def test_a_record_written_while_a_run_waited_for_the_lock_is_not_trained_again(tmp_path, monkeypatch):
    import lerobot.datasets

    class Meta:
        episodes, total_frames, total_episodes = {"tasks": [["lift"]] * 10}, 100, 10

    record = tmp_path / "results" / "defaults__seed0.json"
    real_lock = sweep.model_lock

    def lock_then_record(folder):  # the run holding the lock finishes its record while this one waits for it
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps({"rows": [{"variant": "defaults", "seed": 0, "success": 0.5}]}))
        return real_lock(folder)

    rows = []
    monkeypatch.setattr(lerobot.datasets, "LeRobotDatasetMetadata", lambda repo_id, root: Meta())
    monkeypatch.setattr(sweep, "model_lock", lock_then_record)
    monkeypatch.setattr(sweep, "run_variant", lambda *a: pytest.fail("trained a run whose record exists"))
    monkeypatch.setattr(sweep, "print_table", rows.extend)
    monkeypatch.setattr(sys, "argv", ["sweep.py", "--repo-id", "local/lift", "--root", str(tmp_path), "--variant",
                                      "defaults={}", "--seeds", "0", "--save", str(tmp_path / "models"),
                                      "--results", str(tmp_path / "results")])
    sweep.main()
    assert rows == [{"variant": "defaults", "seed": 0, "success": 0.5}]
