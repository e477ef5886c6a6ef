"""Pick a headless OpenGL backend for MuJoCo before any simulator is imported.

MuJoCo chooses its GL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported. On a machine
without a display, :func:`ensure_mujoco_gl` probes ``egl`` then ``osmesa`` in a throw-away subprocess
(a failed GL context can abort the process that tries it), keeps the first that renders, and exports
it. When none works it raises an error that names the fix.
"""

from __future__ import annotations

import os
import subprocess
import sys

HEADLESS_BACKENDS = ("egl", "osmesa")

_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "r.render()\n"
)


def probe_backend(backend: str, timeout_s: float = 60.0) -> str | None:
    """None when ``backend`` renders here, else the tail of the error it gave."""
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend == "osmesa":
        env.setdefault("PYOPENGL_PLATFORM", "osmesa")
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return f"timed out after {timeout_s:.0f}s"
    if proc.returncode == 0:
        return None
    lines = (proc.stderr or proc.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit status {proc.returncode}"


def ensure_mujoco_gl() -> str:
    """Return the MuJoCo GL backend to use, exporting ``MUJOCO_GL`` if it was unset.

    A backend the user set explicitly is kept as is. Otherwise, with a ``DISPLAY`` the default (glfw)
    is left alone; without one the headless backends are probed in order.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    if os.environ.get("DISPLAY"):
        return "glfw"
    if "mujoco" in sys.modules:
        raise RuntimeError(
            "mujoco was imported before a headless GL backend was chosen and no DISPLAY is set; "
            "set MUJOCO_GL=egl (or osmesa) in the environment before starting Python"
        )
    errors = {}
    for backend in HEADLESS_BACKENDS:
        err = probe_backend(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            if backend == "osmesa":
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            return backend
        errors[backend] = err
    tried = "; ".join(f"{b}: {e}" for b, e in errors.items())
    raise RuntimeError(
        "no headless OpenGL backend works for MuJoCo rendering (tried " + tried + "). Install EGL or "
        "OSMesa (Debian/Ubuntu: `apt-get install libegl1 libgl1` or `apt-get install libosmesa6`) and set "
        "MUJOCO_GL=egl or MUJOCO_GL=osmesa, or run with a display and MUJOCO_GL=glfw"
    )
