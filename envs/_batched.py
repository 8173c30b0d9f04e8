"""Pieces shared by rlpipe's own batched environments (the maze, the MuJoCo cart-pole and the
batched CartPole-v1)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv


def check_max_steps(max_steps: int | None) -> None:
    """Fail, naming the value, unless ``max_steps`` (an episode's step limit) is None or >= 1."""
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be None or an int >= 1, got {max_steps!r}")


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


def step_entries(
    entries: dict[str, torch.Tensor], *, terminated: torch.Tensor, truncated: torch.Tensor
) -> dict[str, torch.Tensor]:
    """``entries`` plus the three flags (``[N, 1]`` each), ``done = terminated | truncated``."""
    return {
        **entries,
        "done": terminated | truncated,
        "terminated": terminated,
        "truncated": truncated,
    }


def transition(
    entries: dict[str, torch.Tensor],
    *,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    device: torch.device,
) -> TensorDict:
    """A step's (or reset's) TensorDict: ``step_entries`` of the arguments."""
    return TensorDict(
        step_entries(entries, terminated=terminated, truncated=truncated),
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


class TensorStepEnv(EnvBase):
    """A batched env that also steps and resets on NumPy arrays, with no TensorDict built.

    A subclass writes ``step_numpy(action)`` (one step of every env for an ``[N, ...]`` action:
    the entries of ``env.step(td)["next"]`` as new NumPy arrays, the three flags included) and
    ``reset_numpy(ids)`` (reset envs ``ids``: the observation entries of every env). TorchRL's
    ``step`` and ``reset`` go through the same two methods, so the arrays hold the values
    TorchRL gives, to the bit; ``rlpipe.collectors.RolloutCollector`` uses them to skip
    TorchRL's per-step layers and the per-step tensors (``step_tensors`` and
    ``reset_tensors`` give them as tensors on the env's device).
    """

    def step_numpy(self, action: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def reset_numpy(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def step_returns(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What an evaluation reads of ``step_numpy(action)``: the float32 ``observation``,
        ``episode_reward`` as ``[N]`` float32 and ``done`` as ``[N]`` bool. A subclass may
        compute just these (the same values, as new arrays)."""
        step = self.step_numpy(action)
        return step["observation"], step["episode_reward"].reshape(-1), step["done"].reshape(-1)

    def returns_numpy(
        self, act: Callable[[np.ndarray], np.ndarray], observation: np.ndarray, steps: int
    ) -> np.ndarray | None:
        """Each env's return after ``steps`` steps of ``act(observation)`` from the current
        state (``[N]`` float64 of the float32 ``episode_reward``), where this env has a faster
        way to it than ``steps`` calls of ``step_returns`` and no episode ends before the last
        step; else None, and the caller steps it (the default)."""
        return None

    def _tensors(self, arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {key: torch.from_numpy(value).to(self.device) for key, value in arrays.items()}

    def step_tensors(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """``step_numpy`` on tensors: the next entries for ``action``, on the env's device."""
        return self._tensors(self.step_numpy(action.detach().cpu().numpy()))

    def reset_tensors(self, ids: np.ndarray) -> dict[str, torch.Tensor]:
        """Reset envs ``ids``: the keys of ``env.reset(td)`` for every env (the others' current
        observations), every flag False."""
        flags = not_done(self.batch_size[0], self.device)
        entries = self._tensors(self.reset_numpy(ids))
        return step_entries(entries, terminated=flags, truncated=flags.clone())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        entries = self.step_tensors(tensordict.get("action"))
        return TensorDict(entries, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        entries = self.reset_tensors(reset_ids(tensordict, self.batch_size[0]))
        return TensorDict(entries, batch_size=self.batch_size, device=self.device)

    def _step_and_maybe_reset(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's ``step``, ``step_mdp`` and partial reset (what its ``Collector`` and
        ``rollout`` call every step) in one pass over ``step_tensors`` and ``reset_tensors``:
        the same two TensorDicts as ``EnvBase``'s, to the bit (``tests/test_envs.py``), without
        its per-step checks and key walks. A step with ``_step`` or a preset ``next`` takes
        ``EnvBase``'s path."""
        if "_step" in tensordict or "next" in tensordict:
            return super()._step_and_maybe_reset(tensordict)
        if tensordict.device != self.device:
            tensordict = tensordict.to(self.device)
        entries = self.step_tensors(tensordict.get("action"))
        tensordict.set("next", TensorDict(entries, batch_size=self.batch_size, device=self.device))
        root = tensordict.exclude("next")
        done = entries["done"].reshape(-1)
        if not done.any():
            root.update({key: value for key, value in entries.items() if key != "reward"})
            return tensordict, root
        reset = done.cpu().numpy()
        carried = self.reset_tensors(np.flatnonzero(reset))
        if not reset.all():
            # TorchRL's partial reset (``_update_during_reset``) gives zeros, in the envs it
            # resets, for every entry the reset does not write (the action, the policy's
            # outputs...), as new tensors: a structure of new TensorDicts, so that the input's
            # nested ones keep theirs.
            root = root.clone(recurse=False)
            for key in [key for key in root.keys(True, True) if key not in carried]:
                value = root.get(key)
                rows = done.reshape(-1, *[1] * (value.ndim - 1))
                root.set(key, value.masked_fill(rows, 0))
        root.update(carried)
        return tensordict, root


class TensorStepTransformedEnv(TransformedEnv):
    """The ``TransformedEnv`` that ``envs.make_env`` wraps a ``TensorStepEnv`` in: while it
    holds no transform, ``step_and_maybe_reset`` is the base env's one-pass step; with one, it
    is ``TransformedEnv``'s."""

    def _step_and_maybe_reset(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase]:
        base = self.base_env
        if len(self.transform) == 0 and isinstance(base, TensorStepEnv):
            return base._step_and_maybe_reset(tensordict)
        return super()._step_and_maybe_reset(tensordict)


def step_flags(terminated: np.ndarray, truncated: np.ndarray) -> dict[str, np.ndarray]:
    """The three ``[N, 1]`` flags of a step from ``[N]`` arrays, each a new array."""
    return {
        "done": (terminated | truncated)[:, None],
        "terminated": terminated[:, None].copy(),
        "truncated": truncated[:, None].copy(),
    }
