"""Pieces shared by rlpipe's own batched environments (the maze, the MuJoCo cart-pole and the
batched CartPole-v1)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded


def done_spec(num_envs: int, device: torch.device) -> Composite:
    """``done``, ``terminated`` and ``truncated`` flags, ``[num_envs, 1]`` bool each."""
    flag = Categorical(2, shape=(num_envs, 1), dtype=torch.bool)
    return Composite(
        done=flag,
        terminated=flag.clone(),
        truncated=flag.clone(),
        shape=(num_envs,),
        device=device,
    )


def reward_spec(num_envs: int, device: torch.device) -> Composite:
    """A float32 ``reward`` of shape ``[num_envs, 1]``."""
    shape = (num_envs,)
    return Composite(
        reward=Unbounded(shape=(*shape, 1), dtype=torch.float32), shape=shape, device=device
    )


def transition(
    entries: dict[str, torch.Tensor],
    *,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    device: torch.device,
) -> TensorDict:
    """A step's (or reset's) TensorDict: ``entries`` plus the three flags (``[N, 1]`` each),
    with ``done = terminated | truncated``."""
    return TensorDict(
        {
            **entries,
            "done": terminated | truncated,
            "terminated": terminated,
            "truncated": truncated,
        },
        batch_size=[terminated.shape[0]],
        device=device,
    )


def reset_ids(tensordict: TensorDictBase | None, num_envs: int) -> np.ndarray:
    """Indices of the envs a ``_reset`` call resets: those its ``_reset`` mask marks, or all."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return np.arange(num_envs)
    return np.flatnonzero(reset.reshape(-1).cpu().numpy())


def not_done(num_envs: int, device: torch.device) -> torch.Tensor:
    """``[num_envs, 1]`` all-False flags, as a reset returns them."""
    return torch.zeros(num_envs, 1, dtype=torch.bool, device=device)


def reset_transition(entries: dict[str, torch.Tensor], device: torch.device) -> TensorDict:
    """A reset's TensorDict: ``entries`` with every flag False."""
    num_envs = next(iter(entries.values())).shape[0]
    flags = not_done(num_envs, device)
    return transition(entries, terminated=flags, truncated=flags.clone(), device=device)
