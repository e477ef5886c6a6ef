"""Shared test setup: headless rendering, offline Hub, fixture locations."""

import os
from pathlib import Path

# Before anything imports mujoco / huggingface_hub.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
#: fixtures generated from real simulator rollouts by the makers in tests/fixtures/ (git-ignored)
GENERATED = REPO_ROOT / "tests" / "fixtures" / "generated"


@pytest.fixture(scope="session")
def generated_dir() -> Path:
    GENERATED.mkdir(parents=True, exist_ok=True)
    return GENERATED


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment for CLI subprocesses: headless GL, offline Hub, no wandb."""
    env = dict(os.environ)
    env.update(MUJOCO_GL=env.get("MUJOCO_GL", "egl"), HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               WANDB_MODE="disabled", TOKENIZERS_PARALLELISM="false")
    env.update(extra)
    return env
