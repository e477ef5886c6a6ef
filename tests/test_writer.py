"""The shared dataset writer and the console scripts' error contract: ``--overwrite`` swaps without ever
leaving no dataset, interrupted swaps are finished or undone, targets that are not datasets are never
deleted, and only bad input (a DataError) exits 2 while a bug in the code stays a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import entries

from lerobot_gralp import cli
from lerobot_gralp.data import d4rl as d4rl_conv
from lerobot_gralp.data.layout import Layout
from lerobot_gralp.data.writer import (
    DataError,
    Episode,
    TargetExistsError,
    check_target,
    recover_interrupted_writes,
    reward_done_success,
    write_lerobot_dataset,
)

LAYOUT = Layout(state_dim=2, action_dim=1, has_success=False)


def tiny_episode(value: float, n: int = 3) -> Episode:
    frames = {"observation.state": np.full((n, 2), value, np.float32), "action": np.full((n, 1), value, np.float32),
              **reward_done_success(np.zeros(n), terminal_at_end=False)}
    return Episode(frames, "t")


def write(root: Path, value: float, *, overwrite: bool = False, episodes=None):
    eps = episodes if episodes is not None else [tiny_episode(value)]
    return write_lerobot_dataset(eps, repo_id="local/t", root=root, fps=10, layout=LAYOUT, overwrite=overwrite)


def stored_value(root: Path) -> float:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/t", root=root)
    return float(np.stack(list(ds.hf_dataset.with_format("numpy")["action"])).reshape(-1)[0])


def dead_pid() -> int:
    """The pid of a process that has exited (so a folder suffixed with it belongs to a dead writer)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_overwrite_replaces_the_dataset_and_leaves_no_copy_aside(tmp_path):
    root = tmp_path / "ds"
    write(root, 1.0)
    write(root, 2.0, overwrite=True)
    assert stored_value(root) == 2.0
    assert entries(tmp_path) == ["ds"]


def test_a_failed_overwrite_keeps_the_old_dataset(tmp_path):
    root = tmp_path / "ds"
    write(root, 1.0)
    bad = tiny_episode(np.nan)
    with pytest.raises(DataError, match="non-finite"):
        write(root, 0.0, overwrite=True, episodes=[tiny_episode(2.0), bad])
    assert stored_value(root) == 1.0
    assert entries(tmp_path) == ["ds"]


def test_overwrite_renames_the_old_dataset_aside_before_the_new_one_in(tmp_path, monkeypatch):
    """If the rename of the new dataset onto root fails, the old one is still there (never deleted first)."""
    from lerobot_gralp.data import writer

    root = tmp_path / "ds"
    write(root, 1.0)
    real_replace = os.replace

    def replace(src, dst):
        if Path(src).name.startswith(".ds.partial-"):
            assert not root.exists(), "the old dataset should be aside when the new one moves in"
            raise OSError("simulated failure between the two renames")
        return real_replace(src, dst)

    monkeypatch.setattr(writer.os, "replace", replace)
    with pytest.raises(OSError, match="simulated"):
        write(root, 2.0, overwrite=True)
    monkeypatch.setattr(writer.os, "replace", real_replace)
    assert stored_value(root) == 1.0
    assert entries(tmp_path) == ["ds"]


def test_swap_killed_between_its_renames_is_undone_by_the_next_run(tmp_path):
    """A kill after the old dataset was renamed aside and before the new one was renamed in leaves no
    dataset at root: the next write (or check) puts the old one back, then refuses without --overwrite."""
    root = tmp_path / "ds"
    write(root, 1.0)
    pid = dead_pid()
    os.replace(root, tmp_path / f".ds.old-{pid}")
    (tmp_path / f".ds.partial-{pid}").mkdir()  # the finished new copy that never got renamed in
    with pytest.raises(TargetExistsError, match="--overwrite"):
        write(root, 2.0)
    assert stored_value(root) == 1.0
    assert entries(tmp_path) == ["ds"]


def test_swap_killed_before_deleting_the_old_copy_is_finished_by_the_next_run(tmp_path):
    root = tmp_path / "ds"
    write(root, 2.0)
    old = tmp_path / f".ds.old-{dead_pid()}"
    write(tmp_path / "other", 1.0)
    os.replace(tmp_path / "other", old)  # the swap completed; the old copy was not yet deleted
    recover_interrupted_writes(root)
    assert stored_value(root) == 2.0 and not old.exists()


def test_a_second_writer_is_refused_while_one_holds_the_lock(tmp_path):
    root = tmp_path / "ds"
    lock = tmp_path / ".ds.lock"
    holder = subprocess.Popen([sys.executable, "-c", f"import fcntl, os, sys, time; fd = os.open({str(lock)!r}, "
                               "os.O_RDWR | os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); "
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        old = tmp_path / ".ds.old-1"
        old.mkdir()  # a live writer's copy aside: must not be touched
        with pytest.raises(TargetExistsError, match="another process is writing"):
            write(root, 1.0)
        assert old.exists() and not root.exists()
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone, so its copy aside is a dead writer's: put back at root (which then exists)
    with pytest.raises(TargetExistsError, match="already exists"):
        check_target(root, overwrite=False)
    assert root.is_dir() and not old.exists()


def test_something_appearing_at_root_during_the_write_is_never_replaced(tmp_path):
    """A folder created at root while the dataset is being written is not renamed aside and deleted."""
    root = tmp_path / "ds"

    def episodes():
        yield tiny_episode(1.0)
        root.mkdir()
        (root / "precious.txt").write_text("keep")
        yield tiny_episode(2.0)

    with pytest.raises(TargetExistsError, match="already exists"):
        write(root, 0.0, episodes=episodes())
    assert (root / "precious.txt").read_text() == "keep" and entries(tmp_path) == ["ds"]
    with pytest.raises(TargetExistsError, match="without meta/info.json"):
        write(root, 0.0, overwrite=True)


def test_links_are_checked_not_written_through(tmp_path):
    real = tmp_path / "real"
    write(real, 1.0)
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(TargetExistsError, match="a file or a link"):
        write(link, 2.0, overwrite=True)
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(TargetExistsError, match="already exists"):
        write(dangling, 2.0)
    assert stored_value(real) == 1.0 and not (tmp_path / "nowhere").exists()


def test_overwrite_never_deletes_what_is_not_a_dataset(tmp_path):
    plain = tmp_path / "file.txt"
    plain.write_text("keep")
    with pytest.raises(TargetExistsError, match="not a dataset folder"):
        check_target(plain, overwrite=True)
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep")
    with pytest.raises(TargetExistsError, match="without meta/info.json"):
        write(folder, 1.0, overwrite=True)
    assert plain.read_text() == "keep" and (folder / "notes.txt").read_text() == "keep"
    with pytest.raises(TargetExistsError, match="is a file"):
        check_target(plain / "below", overwrite=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    write(empty, 3.0, overwrite=True)  # an empty folder may be replaced
    assert stored_value(empty) == 3.0


# ----------------------------------------------------------------------------------------------
# Console scripts: bad input exits 2 with the error; a bug is a traceback
# ----------------------------------------------------------------------------------------------
def test_overwrite_onto_a_plain_file_exits_2_through_the_console_script(fx, tmp_path):
    from conftest import last_line, subprocess_env

    target = tmp_path / "ds"
    target.write_text("not a dataset")
    proc = subprocess.run([str(Path(sys.executable).parent / "gralp-convert"), "d4rl", str(fx / "d4rl" / "pen.hdf5"),
                           "--env", "pen", "--repo-id", "local/p", "--root", str(target), "--overwrite"],
                          env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "gralp-convert: error:" in proc.stderr and "not a dataset folder" in proc.stderr
    assert last_line(proc).startswith("gralp-convert: error:") and target.read_text() == "not a dataset"


def test_only_data_errors_exit_2_and_a_bug_is_a_traceback(monkeypatch, tmp_path, capsys):
    args = ["d4rl", "x.hdf5", "--env", "pen", "--repo-id", "local/p", "--root", str(tmp_path / "out")]

    def bad_input(_args):
        raise DataError("broken", file="x.hdf5", key="rewards", episode=3)

    monkeypatch.setattr(d4rl_conv, "run", bad_input)
    assert cli.convert_main(args) == 2
    assert "gralp-convert: error: file 'x.hdf5', key 'rewards', episode 3: broken" in capsys.readouterr().err
    for bug in (KeyError("observations"), ValueError("shapes (3,) and (4,) not aligned"), FileNotFoundError("x")):
        def buggy(_args, bug=bug):
            raise bug

        monkeypatch.setattr(d4rl_conv, "run", buggy)
        with pytest.raises(type(bug)):
            cli.convert_main(args)


def test_diagnose_reports_a_missing_checkpoint_as_bad_input(tmp_path, capsys):
    code = cli.diagnose_main([str(tmp_path / "nope"), "--repo-id", "local/x", "--root", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "no config.json" in err and str(tmp_path / "nope") in err


def test_target_exists_error_is_a_data_error_and_a_file_exists_error(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "meta").mkdir()
    (root / "meta" / "info.json").write_text(json.dumps({}))
    with pytest.raises(DataError) as info:
        check_target(root, overwrite=False)
    assert isinstance(info.value, FileExistsError) and "already exists" in str(info.value)
