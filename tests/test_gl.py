"""envs.gl: the OpenGL backend is chosen before dm-control, quietly."""

import os
import subprocess
import sys

import pytest

from envs import gl


def test_import_envs_without_a_display_prints_nothing(root):
    environ = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL")}
    result = subprocess.run(
        [sys.executable, "-c", "import envs, os; print(os.environ['MUJOCO_GL'])"],
        capture_output=True,
        text=True,
        cwd=root,
        env=environ,
        timeout=120,
    )
    assert result.returncode == 0 and result.stderr == ""
    assert result.stdout.strip() in ("egl", "osmesa", "disable")


def test_a_users_choice_is_kept_and_no_backend_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl.choose_backend() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(gl.ctypes.util, "find_library", lambda name: None)
    assert gl.choose_backend() == "disable"
    with pytest.raises(gl.RenderingUnavailable, match=r"apt-get install libegl1.*MUJOCO_GL"):
        gl.require_backend()
