"""Which OpenGL backend MuJoCo and dm-control render with, chosen before dm-control is imported.

dm-control reads ``MUJOCO_GL`` once, at import. Left unset, it tries GLFW first, which on a
machine without a display prints ``GLFWError: ... DISPLAY environment variable is missing`` on
every import. ``choose_backend`` sets it where the user has not: the display's GLFW when there
is one, else off-screen EGL, else OSMesa, else ``disable`` (then rendering raises
``RenderingUnavailable``, naming the variable and the packages to install).
"""

from __future__ import annotations

import ctypes.util
import os

MISSING = (
    "no OpenGL backend for off-screen rendering: install EGL (Debian/Ubuntu: apt-get install "
    "libegl1) or OSMesa (apt-get install libosmesa6), or set MUJOCO_GL to a backend that works "
    "here (egl, osmesa, glfw with a display)"
)


class RenderingUnavailable(RuntimeError):
    """No OpenGL backend could render on this machine."""


def choose_backend() -> str:
    """Set ``MUJOCO_GL`` unless it is set already; return the backend in use."""
    if "MUJOCO_GL" not in os.environ:
        if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            backend = "glfw"
        elif ctypes.util.find_library("EGL"):
            backend = "egl"
        elif ctypes.util.find_library("OSMesa"):
            backend = "osmesa"
        else:
            backend = "disable"
        os.environ["MUJOCO_GL"] = backend
    return os.environ["MUJOCO_GL"]


def require_backend() -> str:
    """The backend, or ``RenderingUnavailable`` if rendering is switched off or impossible."""
    backend = choose_backend()
    if backend in ("disable", "disabled", "off", "false", "0"):
        raise RenderingUnavailable(MISSING + f" (MUJOCO_GL={backend})")
    return backend
