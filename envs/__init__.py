"""rlpipe's environments, each chosen by an id string through one factory, ``make_env``.

What is known of an env id before it is built (``ENV_IDS``, ``GOALS``, ``env_record``) comes
from ``envs.registry`` and costs no import of torch; the env classes and ``make_env`` are
imported on first use, so a recipe checks its options against the records first. Importing
``envs`` registers the gymnasium ids (``gymnasium.make("rlpipe/cartpole-swingup-v0")``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from envs.gl import choose_backend

choose_backend()  # before anything imports dm-control, which reads MUJOCO_GL once

from envs.registry import (
    CONTROL_STEPS,
    DMC_TASKS,
    ENV_IDS,
    ENVS,
    GOALS,
    GYM_ID,
    GYM_IDS,
    MAZE_MAX_STEPS,
    EnvRecord,
    env_record,
    register_gymnasium,
)

if TYPE_CHECKING:
    from envs._make import make_env
    from envs.cartpole import DiscreteActions, cartpole_observations
    from envs.cartpole_gym import CartpoleGymEnv, CartpoleVectorEnv
    from envs.cartpole_v1 import BatchedCartPoleEnv
    from envs.maze import DEFAULT_LAYOUT, MazeEnv, MazeModel
    from envs.maze_gym import MazeGymEnv
    from envs.mujoco_cartpole import MujocoCartpoleEnv

_LAZY = {
    "make_env": "envs._make",
    "DiscreteActions": "envs.cartpole",
    "cartpole_observations": "envs.cartpole",
    "CartpoleGymEnv": "envs.cartpole_gym",
    "CartpoleVectorEnv": "envs.cartpole_gym",
    "BatchedCartPoleEnv": "envs.cartpole_v1",
    "DEFAULT_LAYOUT": "envs.maze",
    "MazeEnv": "envs.maze",
    "MazeModel": "envs.maze",
    "MazeGymEnv": "envs.maze_gym",
    "MujocoCartpoleEnv": "envs.mujoco_cartpole",
}
"""The names that need torch, TorchRL or MuJoCo, and the module each comes from."""


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


register_gymnasium()

__all__ = [
    "CONTROL_STEPS",
    "DEFAULT_LAYOUT",
    "DMC_TASKS",
    "ENVS",
    "ENV_IDS",
    "GOALS",
    "GYM_ID",
    "GYM_IDS",
    "MAZE_MAX_STEPS",
    "BatchedCartPoleEnv",
    "CartpoleGymEnv",
    "CartpoleVectorEnv",
    "DiscreteActions",
    "EnvRecord",
    "MazeEnv",
    "MazeGymEnv",
    "MazeModel",
    "MujocoCartpoleEnv",
    "cartpole_observations",
    "env_record",
    "make_env",
]
