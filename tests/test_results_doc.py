"""The tables of docs/RESULTS.md and the README are what results/ holds (scripts/results_table.py --check), and
the check can fail."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "results_table.py"


def check(doc: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--check", str(doc)], capture_output=True, text=True,
                          cwd=REPO)


@pytest.mark.parametrize("doc", ["docs/RESULTS.md", "README.md"])
def test_results_doc_agrees_with_recorded_runs(doc):
    out = check(REPO / doc)
    assert out.returncode == 0, out.stdout + out.stderr
    checked = re.search(r": (\d+) tables agree with results/", out.stdout)
    assert checked and int(checked.group(1)) > 0, out.stdout  # a document without marked tables checks nothing


def test_check_fails_on_a_changed_number_and_write_repairs_it(tmp_path):
    doc = (REPO / "docs" / "RESULTS.md").read_text()
    assert "75% +- 17% (80%, 94%, 52%)" in doc
    bad = tmp_path / "RESULTS.md"
    bad.write_text(doc.replace("75% +- 17% (80%, 94%, 52%)", "85% +- 17% (80%, 94%, 52%)", 1))
    out = check(bad)
    assert out.returncode != 0 and "+| test_lift_clean" in out.stdout
    subprocess.run([sys.executable, str(SCRIPT), "--write", str(bad)], check=True, capture_output=True, cwd=REPO)
    assert bad.read_text() == doc
    assert check(bad).returncode == 0


def test_variants_keeps_only_the_named_variants():
    out = subprocess.run([sys.executable, str(SCRIPT), "results/test_lift_clean", "--variants", "gralp", "--keys",
                          "success"], capture_output=True, text=True, cwd=REPO, check=True).stdout
    assert "| gralp | 0,1,2 | test x 50 | 75% +- 17% (80%, 94%, 52%) |" in out
    assert "std_floor" not in out and len(out.strip().splitlines()) == 3


def write_runs(folder: Path, variant: str, successes_per_seed: dict[int, list[int]], split: str = "test",
               name: str | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rows = [{"variant": variant, "seed": seed, "eval_split": split, "successes": s, "success": sum(s) / len(s)}
            for seed, s in successes_per_seed.items()]
    (folder / f"{name or variant}.json").write_text(json.dumps({"repo_id": "local/x", "rows": rows}))


def summary(spec: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--summary", str(spec)], capture_output=True, text=True,
                          cwd=REPO)


def test_summary_is_one_row_per_dataset_with_the_named_runs(tmp_path):
    # GRALP: seeds at 1/2, 1, 1/2 -> mean 2/3, std sqrt(((1/6)^2 * 2 + (1/3)^2) / 3) = 0.2357 -> 67% +- 24%
    write_runs(tmp_path / "a", "gralp", {0: [1, 0], 1: [1, 1], 2: [0, 1]})
    write_runs(tmp_path / "a", "other", {0: [0, 0]})  # another variant in the same folder is not picked
    write_runs(tmp_path / "a", "gralp", {0: [0, 0], 1: [0, 0]}, split="validation", name="val")  # nor validation
    write_runs(tmp_path / "b", "act", {0: [1, 0, 0, 0]})
    write_runs(tmp_path / "c", "bc", {0: [1, 1], 1: [0, 1]})  # two seeds: 100%, 50% -> 75% +- 25%
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"setting_column": "setting", "columns": ["GRALP", "ACT", "BC"], "rows": [
        {"data": "Lift", "setting": "preset", "goal": ">= 90%", "cells": {
            "GRALP": {"runs": str(tmp_path / "a"), "variant": "gralp", "mark": " (a)"},
            "ACT": {"runs": str(tmp_path / "b"), "variant": "act"}}},
        {"data": "Can", "cells": {"ACT": {"runs": str(tmp_path / "b"), "variant": "act"},
                                  "BC": {"runs": str(tmp_path / "c"), "variant": "bc"}}}]}))
    out = summary(spec)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "| data | setting | GRALP | ACT | BC | goal |", "|---|---|---|---|---|---|",
        "| Lift | preset | 67% +- 24% (50%, 100%, 50%) (a) | 25% (1 seed) | not run | >= 90% |",
        "| Can |  | not run | 25% (1 seed) | 75% +- 25% (100%, 50%) (2 seeds) |  |"]


def test_summary_train_minutes_spans_the_runs_each_column_shows(tmp_path):
    def runs(folder: Path, variant: str, times: list[dict]) -> None:
        folder.mkdir()
        rows = [{"variant": variant, "seed": seed, "eval_split": "test", "successes": [1], "success": 1.0, **t}
                for seed, t in enumerate(times)]
        (folder / "r.json").write_text(json.dumps({"repo_id": "local/x", "rows": rows}))

    # GRALP: one lerobot-train run (train_s), one in-process (its stages add up), one that loaded its model
    runs(tmp_path / "g", "gralp", [{"train_s": 600.0}, {"train_s_stage1": 1200.0, "train_s_stage2": 1800.0},
                                   {"train_s_stage1": float("nan"), "train_s_stage2": float("nan")}])
    runs(tmp_path / "a", "act", [{"train_s": 1230}])  # a whole number of seconds is a time too
    runs(tmp_path / "o", "other", [{"train_s": 99999.0}])  # not in the summary: not counted
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"columns": ["GRALP", "ACT"], "rows": [
        {"data": "Lift", "cells": {"GRALP": {"runs": str(tmp_path / "g"), "variant": "gralp"},
                                   "ACT": {"runs": str(tmp_path / "a"), "variant": "act"}}}]}))
    out = subprocess.run([sys.executable, str(SCRIPT), "--summary", str(spec), "--train-minutes"],
                         capture_output=True, text=True, cwd=REPO, check=True).stdout
    assert out.splitlines() == [
        "GRALP: 10-50 minutes of training per run (2 runs; 1 run evaluated loaded models, their training recorded "
        "elsewhere)", "ACT: 20-20 minutes of training per run (1 run)"]
    refused = subprocess.run([sys.executable, str(SCRIPT), "--train-minutes"], capture_output=True, text=True, cwd=REPO)
    assert refused.returncode == 2 and "--train-minutes needs --summary SPEC" in refused.stderr


def test_summary_refuses_a_cell_it_cannot_regenerate(tmp_path):
    write_runs(tmp_path / "a", "gralp", {0: [1]})
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"columns": ["GRALP"], "rows": [
        {"data": "Lift", "cells": {"GRALP": {"runs": str(tmp_path / "a"), "variant": "gralp_typo"}}}]}))
    out = summary(spec)
    assert out.returncode != 0 and "'gralp_typo'" in out.stderr and "column 'GRALP'" in out.stderr
    spec.write_text(json.dumps({"columns": ["GRALP"], "rows": [
        {"data": "Lift", "cells": {"ACT": {"runs": str(tmp_path / "a"), "variant": "gralp"}}}]}))
    out = summary(spec)
    assert out.returncode != 0 and "['ACT']" in out.stderr
    write_runs(tmp_path / "a", "gralp", {0: [0]}, name="again")  # a second test run of seed 0: which one?
    spec.write_text(json.dumps({"columns": ["GRALP"], "rows": [
        {"data": "Lift", "cells": {"GRALP": {"runs": str(tmp_path / "a"), "variant": "gralp"}}}]}))
    out = summary(spec)
    assert out.returncode != 0 and "several test runs" in out.stderr and "seeds [0, 0]" in out.stderr
    write_runs(tmp_path / "v", "gralp", {0: [1]}, split="validation")  # validation runs only: nothing to show
    spec.write_text(json.dumps({"columns": ["GRALP"], "rows": [
        {"data": "Lift", "cells": {"GRALP": {"runs": str(tmp_path / "v"), "variant": "gralp"}}}]}))
    out = summary(spec)
    assert out.returncode != 0 and "no test runs of variant 'gralp'" in out.stderr
    spec.write_text(json.dumps({"episodes": 50, "columns": ["GRALP"], "rows": [  # 1 test episode, not 50
        {"data": "Lift", "cells": {"GRALP": {"runs": str(tmp_path / "b"), "variant": "act"}}}]}))
    write_runs(tmp_path / "b", "act", {0: [1]})
    out = summary(spec)
    assert out.returncode != 0 and "evaluated [1] test episodes, the summary says 50" in out.stderr


def test_readme_has_the_summary_table():
    assert "<!-- results_table: --summary docs/results_summary.json -->" in (REPO / "README.md").read_text()
