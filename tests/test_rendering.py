"""Headless GL backend selection: a working backend is exported, none working is a clear error."""

import subprocess
import sys

import pytest
from conftest import subprocess_env

from lerobot_gralp.envs import rendering


def test_unset_backend_is_probed_and_exported():
    env = subprocess_env()
    env.pop("MUJOCO_GL", None)
    env.pop("DISPLAY", None)
    code = ("import os; from lerobot_gralp.envs.rendering import ensure_mujoco_gl; "
            "b = ensure_mujoco_gl(); assert os.environ['MUJOCO_GL'] == b; print(b)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() in rendering.HEADLESS_BACKENDS


def test_explicit_backend_is_kept(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert rendering.ensure_mujoco_gl() == "osmesa"


def test_no_working_backend_names_the_fix(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setattr(rendering, "probe_backend", lambda backend: f"{backend} is broken")
    monkeypatch.setitem(sys.modules, "mujoco", None)
    monkeypatch.delitem(sys.modules, "mujoco")
    with pytest.raises(RuntimeError, match=r"tried egl: egl is broken; osmesa: osmesa is broken.*MUJOCO_GL=egl"):
        rendering.ensure_mujoco_gl()
