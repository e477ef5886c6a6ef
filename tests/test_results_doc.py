"""The tables of docs/RESULTS.md and the README are what results/ holds (scripts/results_table.py --check), and
the check can fail."""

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
