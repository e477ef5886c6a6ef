"""Shared test setup: headless rendering, offline Hub, fixture locations."""

import os
from pathlib import Path

# Before anything imports mujoco / huggingface_hub.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import importlib.util  # noqa: E402
import json  # noqa: E402

import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
#: fixtures generated from real simulator rollouts by the makers in tests/fixtures/ (git-ignored)
GENERATED = REPO_ROOT / "tests" / "fixtures" / "generated"


@pytest.fixture(autouse=True)
def _seed_global_rngs():
    """Seed Python's, NumPy's and torch's global RNGs before every test, so that a test which draws
    from them without its own seed (a shuffled DataLoader, an unseeded randn) sees the same numbers
    on every run and in any test order, instead of passing or failing by chance."""
    import random

    import numpy as np
    import torch

    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def generated_dir() -> Path:
    GENERATED.mkdir(parents=True, exist_ok=True)
    return GENERATED


def _fixture_maker(name: str):
    """The module tests/fixtures/make_<name>_fixtures.py (also runnable as a script)."""
    path = REPO_ROOT / "tests" / "fixtures" / f"make_{name}_fixtures.py"
    spec = importlib.util.spec_from_file_location(f"make_{name}_fixtures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def rs(generated_dir) -> dict:
    """RoboSuite fixtures from real rollouts: folder and manifest (rebuilt when their makers changed)."""
    out = _fixture_maker("robosuite").ensure_fixtures(generated_dir / "robosuite")
    return {"dir": out, **json.loads((out / "manifest.json").read_text())}


@pytest.fixture(scope="session")
def fx(generated_dir) -> Path:
    """D4RL / Minari fixtures from real gymnasium-robotics rollouts (rebuilt when their maker changed)."""
    return _fixture_maker("d4rl").ensure_fixtures(generated_dir / "d4rl")


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment for CLI subprocesses: headless GL, offline Hub, no wandb."""
    env = dict(os.environ)
    env.update(MUJOCO_GL=env.get("MUJOCO_GL", "egl"), HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               WANDB_MODE="disabled", TOKENIZERS_PARALLELISM="false")
    env.update(extra)
    return env


def kill_while_writing(cmd: list[str], root: Path, *, settle: float = 0.5, timeout: float = 240) -> Path:
    """Run ``cmd`` (a console script writing a dataset at ``root``), SIGKILL it once LeRobot's writer has
    started (its temp folder beside ``root`` holds ``meta/info.json``) and ``settle`` seconds more have
    passed, and return that temp folder. Fails if the command ends before it could be killed."""
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(cmd, env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = root.parent / f".{root.name}.partial-{proc.pid}"
    deadline = time.time() + timeout
    try:
        while time.time() < deadline and proc.poll() is None and not (partial / "meta" / "info.json").exists():
            time.sleep(0.02)
        assert proc.poll() is None, f"{cmd[0]} finished (status {proc.returncode}) before it could be killed"
        time.sleep(settle)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert partial.exists(), "the kill did not land while the dataset was being written"
    return partial


def last_line(proc) -> str:
    """The last line a finished console script wrote to stderr (its own error message, after any library
    warnings; a traceback would end in the exception instead)."""
    lines = proc.stderr.strip().splitlines()
    return lines[-1] if lines else ""


def entries(folder: Path) -> list[str]:
    """The names in ``folder``, without the writers' empty ``.<name>.lock`` files."""
    return sorted(p.name for p in folder.iterdir() if not p.name.endswith(".lock"))
