"""``make_env``: every env id's builder (``envs.registry`` holds what is known of each id
before it is built)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torchrl.envs import TransformedEnv

from envs._batched import TensorStepTransformedEnv, check_max_steps
from envs.cartpole import make_dmc_cartpole, make_gym_cartpole
from envs.maze import MazeEnv
from envs.registry import DMC_TASKS, env_record

Builder = Callable[..., TransformedEnv]


def _maze(
    num_envs: int, device: torch.device | str, max_steps: int | None, **options: Any
) -> TransformedEnv:
    maze = MazeEnv(num_envs=num_envs, device=device, max_steps=max_steps, **options)
    return TensorStepTransformedEnv(maze)


def _dmc(task: str) -> Builder:
    def build(
        num_envs: int, device: torch.device | str, max_steps: int | None, **options: Any
    ) -> TransformedEnv:
        return make_dmc_cartpole(
            task, num_envs=num_envs, device=device, max_steps=max_steps, **options
        )

    return build


def _gym(
    num_envs: int, device: torch.device | str, max_steps: int | None, **options: Any
) -> TransformedEnv:
    return make_gym_cartpole(num_envs=num_envs, device=device, max_steps=max_steps, **options)


_BUILDERS: dict[str, Builder] = {
    "maze": _maze,
    **{f"cartpole-{task}": _dmc(task) for task in DMC_TASKS},
    "CartPole-v1": _gym,
}


def make_env(
    env_id: str,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    max_steps: int | None = None,
    **options: Any,
) -> TransformedEnv:
    """Build environment ``env_id`` as a TorchRL env with batch size ``[num_envs]``.

    The batch dimension is always there, ``[1]`` for one env, so code never branches on it.
    Every env carries ``observation`` (float32), ``action``, ``("next", "reward")`` (float32,
    ``[1]``), ``done``/``terminated``/``truncated``, ``step_count`` and ``episode_reward``.

    Args:
        env_id: one of ``ENV_IDS``: ``"maze"``, ``"cartpole-<task>"`` for the dm-control tasks
            balance, balance_sparse, swingup, swingup_sparse, and ``"CartPole-v1"``.
        num_envs: how many independent copies are stepped together.
        seed: seeds the env (copy ``i`` of a batched dm-control or gym env gets ``seed + i``).
        device: where the env's tensors live.
        max_steps: truncate episodes after this many steps (None: the env's own limit, if any).
        **options: per-env options. maze: layout, slip, step_reward, goal_reward, pit_reward,
            start (see ``envs.maze.MazeEnv``); cart-pole tasks: backend ("mujoco", the default,
            or "dm_control"), threads (mujoco backend), discrete_actions (K force levels evenly
            spaced in [-1, 1]), action_repeat (K control steps per step, rewards summed);
            CartPole-v1: backend ("numpy", the default: gymnasium's equations batched, or
            "gymnasium": TorchRL's GymEnv, one gymnasium env per copy).
    """
    accepted = env_record(env_id).make_options
    builder = _BUILDERS[env_id]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(
            f"unknown option(s) {', '.join(map(repr, unknown))} for env {env_id!r}; "
            f"accepted: {', '.join(accepted) or 'none besides num_envs, seed, device, max_steps'}"
        )
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    check_max_steps(max_steps)
    env = builder(num_envs, device, max_steps, **options)
    if seed is not None:
        env.set_seed(seed)
    return env
