"""Headless OpenGL backend choice for MuJoCo rendering (must run before mujoco/robosuite import).

`MUJOCO_GL` defaults to `egl` (Mesa llvmpipe or a GPU driver); when an EGL context cannot be
created here, `osmesa` is used instead. The probe runs once, in a subprocess (a failed EGL import
cannot be undone in-process), and its answer is exported so worker processes skip it. A value the
user set is always respected.
"""
from __future__ import annotations

import os
import subprocess
import sys

_PROBE = "from mujoco.{b} import GLContext; c = GLContext(8, 8); c.make_current(); c.free()"


def _works(backend: str) -> bool:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE.format(b=backend)], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def configure_gl() -> str:
    """Set MUJOCO_GL / PYOPENGL_PLATFORM (egl, else osmesa) unless already set; return the choice."""
    chosen = os.environ.get("MUJOCO_GL")
    if not chosen:
        chosen = "egl" if _works("egl") else ("osmesa" if _works("osmesa") else "egl")
        os.environ["MUJOCO_GL"] = chosen
    if chosen in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen
