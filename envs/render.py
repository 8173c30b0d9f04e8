"""Off-screen frames of every env, as ``[height, width, 3]`` uint8 RGB arrays.

``frame(env, index)`` draws environment ``index`` of a batched env from ``envs.make_env`` in its
current state: the dm-control cart-pole through MuJoCo's own renderer (its ``fixed`` camera,
the view of dm-control's videos), CartPole-v1 as gymnasium draws it (cart, pole and track), the
maze as a grid with the agent's cell marked. MuJoCo renders through the OpenGL backend that
``envs.gl`` picked before dm-control was imported (EGL or OSMesa without a display); where there
is none, ``envs.gl.RenderingUnavailable`` says what to install.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
from torchrl.envs import EnvBase, TransformedEnv

from envs.cartpole_v1 import BatchedCartPoleEnv
from envs.gl import RenderingUnavailable, require_backend
from envs.maze import MazeEnv
from envs.mujoco_cartpole import MujocoCartpoleEnv

HEIGHT, WIDTH = 240, 320


def base_env(env: EnvBase) -> EnvBase:
    """The env under any TorchRL transforms."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def check_size(height: int, width: int) -> None:
    """A ValueError unless a frame of ``height`` x ``width`` pixels can be drawn (>= 16 each)."""
    if height < 16 or width < 16:
        raise ValueError(f"frames must be at least 16x16 pixels, got {height}x{width}")


def frame(env: EnvBase, index: int = 0, *, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """Environment ``index`` of ``env`` as an RGB image ``[height, width, 3]`` (uint8)."""
    check_size(height, width)
    inner = base_env(env)
    if not 0 <= index < inner.batch_size.numel():
        raise IndexError(f"env index {index} out of range for a batch of {inner.batch_size}")
    if isinstance(inner, MujocoCartpoleEnv):
        return _mujoco_frame(inner, index, height, width)
    if isinstance(inner, BatchedCartPoleEnv):
        return cartpole_v1_frame(inner.state(index), inner.physics["x_threshold"], height, width)
    if isinstance(inner, MazeEnv):
        return inner.model.frame(agent=inner.cell(index), height=height, width=width)
    raise ValueError(
        f"no renderer for {type(inner).__name__}: frames are drawn for the envs' default "
        "backends (cart-pole tasks: backend 'mujoco'; CartPole-v1: 'numpy'; the maze)"
    )


class _MujocoScene:
    """An off-screen OpenGL context of ``envs.gl``'s backend and MuJoCo's scene on it.

    The context is made here rather than by ``mujoco.Renderer``, which takes the backend that
    ``MUJOCO_GL`` named when ``mujoco`` was first imported: TorchRL imports ``mujoco`` too, and
    when it comes first (a script that imports ``torchrl`` before ``envs``) that is GLFW, which
    needs a display."""

    def __init__(self, model: Any, height: int, width: int) -> None:
        import mujoco

        backend = require_backend()
        try:
            if backend == "egl":
                from mujoco.egl import GLContext
            elif backend == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            self.context = GLContext(width, height)
            self.context.make_current()
            self.gpu = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as error:
            raise RenderingUnavailable(
                f"MuJoCo could not open an off-screen OpenGL context with MUJOCO_GL={backend} "
                f"({error}); install the system package of that backend (libegl1 for egl, "
                "libosmesa6 for osmesa) or set MUJOCO_GL to one that works here"
            ) from error
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.gpu)
        self.model = model
        self.data = mujoco.MjData(model)
        self.scene = mujoco.MjvScene(model, maxgeom=1000)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "fixed")
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.pixels = np.empty((height, width, 3), dtype=np.uint8)

    def render(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        import mujoco

        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        mujoco.mj_forward(self.model, self.data)
        self.context.make_current()
        mujoco.mjv_updateScene(
            self.model,
            self.data,
            self.option,
            None,
            self.camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self.scene,
        )
        mujoco.mjr_render(self.rect, self.scene, self.gpu)
        mujoco.mjr_readPixels(self.pixels, None, self.rect, self.gpu)
        return np.flipud(self.pixels).copy()


_SCENES: weakref.WeakKeyDictionary[MujocoCartpoleEnv, dict[tuple[int, int], _MujocoScene]]
_SCENES = weakref.WeakKeyDictionary()
"""Each env's off-screen scenes by frame size, made on its first frame, gone with the env."""


def _mujoco_frame(env: MujocoCartpoleEnv, index: int, height: int, width: int) -> np.ndarray:
    cache = _SCENES.setdefault(env, {})
    if (height, width) not in cache:
        cache[height, width] = _MujocoScene(env.mj_model, height, width)
    return cache[height, width].render(*env.physics_state(index))


def cartpole_v1_frame(
    state: np.ndarray, x_threshold: float, height: int = HEIGHT, width: int = WIDTH
) -> np.ndarray:
    """CartPole-v1's state ``(x, x_dot, theta, theta_dot)`` drawn as gymnasium's ``rgb_array``
    render draws it: the track spans +-``x_threshold``, the pole is 1 m long (twice gymnasium's
    half-length 0.5) and ``theta`` is measured from upright, clockwise."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    scale = width / (2 * x_threshold)
    track_y = int(height * 0.75)
    cart_w, cart_h = scale * 0.5, scale * 0.3
    x, theta = float(state[0]), float(state[2])
    cart_x = width / 2 + x * scale
    draw.line([(0, track_y), (width, track_y)], fill=(0, 0, 0), width=1)
    draw.rectangle(
        [cart_x - cart_w / 2, track_y - cart_h / 2, cart_x + cart_w / 2, track_y + cart_h / 2],
        fill=(0, 0, 0),
    )
    pole = scale * 1.0
    tip = (cart_x + pole * np.sin(theta), track_y - pole * np.cos(theta))
    draw.line([(cart_x, track_y), tip], fill=(202, 152, 101), width=max(2, int(scale * 0.1)))
    radius = max(1.0, scale * 0.05)
    draw.ellipse(
        [cart_x - radius, track_y - radius, cart_x + radius, track_y + radius],
        fill=(129, 132, 203),
    )
    return np.asarray(image, dtype=np.uint8).copy()
