"""``RolloutCollector``: TorchRL ``Collector``'s batches over an env that steps on plain tensors
(``envs._batched.TensorStepEnv``: the maze, the MuJoCo cart-pole, the batched CartPole-v1), to
the bit, without TorchRL's per-step layers (a TensorDict built, specs checked and keys moved by
``step_mdp`` every step), which on a worker's 16 cart-poles cost more than the physics."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs._batched import TensorStepEnv
from rlpipe.models import CategoricalSampler

if TYPE_CHECKING:
    from torchrl.collectors import BaseCollector


def whole_batches(frames: int, batch: int) -> int:
    """``frames`` rounded up to whole batches (what a collector delivers)."""
    return -(-frames // batch) * batch


def finished_returns(batch: TensorDictBase) -> torch.Tensor:
    """The returns (``("next", "episode_reward")``) of the episodes that end in ``batch``."""
    done = batch.get(("next", "done")).squeeze(-1)
    return batch.get(("next", "episode_reward")).squeeze(-1)[done]


def tensor_env(env: EnvBase) -> TensorStepEnv | None:
    """The ``TensorStepEnv`` that ``env`` is, or wraps with no transform (as ``envs.make_env``
    gives the maze, the MuJoCo cart-pole and CartPole-v1); None where a transform shapes its
    steps."""
    if isinstance(env, TransformedEnv):
        if len(env.transform) > 0:
            return None
        env = env.base_env
    return env if isinstance(env, TensorStepEnv) else None


def _time_major(value: np.ndarray, steps: int) -> np.ndarray:
    """An uninitialised ``[steps, *value.shape]`` array of ``value``'s dtype."""
    return np.empty((steps, *value.shape), dtype=value.dtype)


def _batch_major(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """``[T, N, ...]`` arrays as contiguous ``[N, T, ...]`` tensors."""
    return {
        key: torch.from_numpy(np.ascontiguousarray(value.swapaxes(0, 1)))
        for key, value in arrays.items()
    }


class RolloutCollector:
    """The batches of TorchRL's ``Collector(env, policy, frames_per_batch=...)``, collected on
    NumPy arrays.

    Each step runs the policy on the observation (``CategoricalSampler.act`` on the tensor, or
    the policy module on a TensorDict of the current entries), ``env.step_numpy(action)`` and,
    for the envs whose episode ended, ``env.reset_numpy(ids)``; the env's entries go into
    time-major arrays allocated once per batch, and the batch is one ``[num_envs, T]``
    TensorDict with the keys, dtypes and values the ``Collector`` writes on the same seeds: the
    current entries, the policy's outputs, ``next`` (the step's entries and reward) and
    ``("collector", "traj_ids")``, autoresets included (``tests/test_collectors.py``). Its
    interface is the ``Collector``'s: iterate it (up to ``total_frames``, -1: for ever),
    ``update_policy_weights_()`` (nothing to do: the policy acts with its own parameters),
    ``shutdown()``. ``device``: where the policy runs and the batch is stored (the env steps on
    the CPU).
    """

    def __init__(
        self,
        env: EnvBase,
        policy: TensorDictModuleBase,
        *,
        frames_per_batch: int,
        total_frames: int = -1,
        device: torch.device | str = "cpu",
        exploration_type: ExplorationType = ExplorationType.RANDOM,
    ) -> None:
        base = tensor_env(env)
        if base is None:
            raise ValueError(
                f"RolloutCollector needs an env that steps on plain tensors (the maze, the "
                f"MuJoCo cart-pole, CartPole-v1), got {type(env).__name__}; use TorchRL's Collector"
            )
        num_envs = int(env.batch_size.numel())
        if len(env.batch_size) != 1 or frames_per_batch % num_envs:
            raise ValueError(
                f"frames_per_batch {frames_per_batch} must be a multiple of the env's batch "
                f"{tuple(env.batch_size)}"
            )
        self.env, self.policy, self.device = base, policy, torch.device(device)
        self.steps, self.total_frames = frames_per_batch // num_envs, total_frames
        self.exploration_type = exploration_type
        self.frames = 0
        self._sampler = policy if isinstance(policy, CategoricalSampler) else None
        self._carried = [*base.full_observation_spec.keys(), *base.full_done_spec.keys()]
        self._traj_ids = np.arange(num_envs)
        self._root = self._reset(np.arange(num_envs))
        spec = getattr(policy, "spec", None)
        known = set(spec.keys(True, True)) if spec is not None else set()
        if any(key not in known for key in policy.out_keys):
            # As TorchRL's Collector does to learn the outputs its spec lacks: one call on the
            # first state, which draws from torch's RNG, so both collectors' actions line up.
            with torch.no_grad(), set_exploration_type(exploration_type):
                outputs = self._policy(self._root)
            if "action" not in outputs:
                raise ValueError(f"the policy writes {sorted(outputs)}, and no 'action'")

    def _reset(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        """Reset envs ``ids``: every env's observation entries, and the flags all False."""
        num_envs = len(self._traj_ids)
        unset = np.zeros((num_envs, 1), dtype=bool)
        entries = self.env.reset_numpy(ids)
        return {**entries, "done": unset, "terminated": unset, "truncated": unset}

    def _policy(self, root: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        if self._sampler is not None:
            return self._sampler.act(torch.from_numpy(root["observation"]).to(self.device))
        tensors = {key: torch.from_numpy(value) for key, value in root.items()}
        tensordict = TensorDict(tensors, batch_size=self.env.batch_size).to(self.device)
        tensordict = self.policy(tensordict)
        return {key: tensordict.get(key) for key in self.policy.out_keys}

    def _action(self, root: dict[str, np.ndarray]) -> np.ndarray:
        """The action alone: a categorical policy's argmax needs no log-probability."""
        if self._sampler is not None and self.exploration_type == ExplorationType.DETERMINISTIC:
            observation = torch.from_numpy(root["observation"]).to(self.device)
            return self._sampler.greedy(observation).cpu().numpy()
        return self._policy(root)["action"].cpu().numpy()

    def rollout(self, *, last: bool = False) -> TensorDictBase:
        """One batch: ``T`` steps of every env, ``[num_envs, T]``. ``last``: no batch follows,
        so the envs that end on its final step are not reset (TorchRL's ``env.rollout`` does
        not reset them either, and a reset draws from the env's RNG); the collector is spent."""
        root, env, steps = self._root, self.env, self.steps
        roots = {key: _time_major(value, steps) for key, value in root.items()}
        nexts: dict[str, np.ndarray] = {}
        traj_ids = np.empty((steps, len(self._traj_ids)), dtype=np.int64)
        outputs: list[dict[str, torch.Tensor]] = []
        with torch.no_grad(), set_exploration_type(self.exploration_type):
            for t in range(steps):
                for key, value in root.items():
                    roots[key][t] = value
                traj_ids[t] = self._traj_ids
                out = self._policy(root)
                step = env.step_numpy(out["action"].cpu().numpy())
                outputs.append(out)
                if not nexts:
                    nexts = {key: _time_major(value, steps) for key, value in step.items()}
                for key, value in step.items():
                    nexts[key][t] = value
                if last and t == steps - 1:
                    break
                done = step["done"].reshape(-1)
                if done.any():
                    ids = np.flatnonzero(done)
                    root = self._reset(ids)
                    first = int(self._traj_ids.max()) + 1
                    self._traj_ids[ids] = np.arange(first, first + len(ids))
                else:
                    # The env's new arrays, not rows of ``nexts``: a matmul's float32 rounding
                    # can depend on where its input starts, and TorchRL's Collector hands the
                    # policy new tensors.
                    root = {key: step[key] for key in self._carried}
        self._root = root
        return TensorDict(
            {
                **_batch_major(roots),
                **{key: torch.stack([o[key] for o in outputs], 1) for key in outputs[0]},
                "next": _batch_major(nexts),
                "collector": _batch_major({"traj_ids": traj_ids}),
            },
            batch_size=[len(self._traj_ids), steps],
            device=self.device,
        )

    def first_returns(self) -> torch.Tensor:
        """Each env's first-episode return (``episode_reward`` at its first ``done``; where
        none ends within the ``T`` steps, the return so far), ``[num_envs]`` float64: what
        ``rollout(last=True)`` shows, with the same steps, resets and RNG draws, and no step
        stored. A policy that reads only the observation acts on what ``env.step_returns``
        gives (no other entry is built), or through ``env.returns_numpy`` where the env has
        it. The collector is spent."""
        root, env = self._root, self.env
        lean = list(self.policy.in_keys) == ["observation"]
        returns = np.full(len(self._traj_ids), np.nan)
        with torch.no_grad(), set_exploration_type(self.exploration_type):
            if lean:

                def act(observation: np.ndarray) -> np.ndarray:
                    return self._action({"observation": observation})

                fast = env.returns_numpy(act, root["observation"], self.steps)
                if fast is not None:
                    return torch.from_numpy(fast)
            for t in range(self.steps):
                action = self._action(root)
                if lean:
                    observation, episode_return, done = env.step_returns(action)
                    step = {"observation": observation}
                else:
                    step = env.step_numpy(action)
                    episode_return = step["episode_reward"].reshape(-1)
                    done = step["done"].reshape(-1)
                if t == self.steps - 1:
                    done = np.ones_like(done)
                first = done & np.isnan(returns)
                if first.any():
                    returns[first] = episode_return[first]
                if t == self.steps - 1:
                    break
                if done.any():
                    root = self._reset(np.flatnonzero(done))
                else:
                    root = step if lean else {key: step[key] for key in self._carried}
        self._root = root
        return torch.from_numpy(returns)

    def __iter__(self) -> Iterator[TensorDictBase]:
        while self.total_frames < 0 or self.frames < self.total_frames:
            batch = self.rollout()
            self.frames += batch.numel()
            yield batch

    def update_policy_weights_(self, *args: Any, **kwargs: Any) -> None:
        """Nothing to send: the policy acts with its own parameters, in this process."""

    def shutdown(self, *args: Any, **kwargs: Any) -> None:
        """Nothing to stop: no process or thread was started."""


def local_collector(
    env: EnvBase,
    policy: Any,
    *,
    frames_per_batch: int,
    total_frames: int = -1,
    device: torch.device | str = "cpu",
) -> BaseCollector | RolloutCollector:
    """A collector in this process: a ``RolloutCollector`` where ``env`` steps on plain
    tensors, else TorchRL's ``Collector`` (the env on the CPU, the policy and the batches on
    ``device``)."""
    if tensor_env(env) is not None:
        return RolloutCollector(
            env,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            device=device,
        )
    from torchrl.collectors import Collector

    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        env_device="cpu",
        policy_device=device,
        storing_device=device,
        auto_register_policy_transforms=False,
    )


class Collection:
    """A run's collector, alive while its batches are read: ``batches`` builds it with
    ``make_collector(total_frames)`` for the frames still to collect (whole batches of
    ``frames_per_batch``), yields its batches as ``[envs, time]`` through ``timed`` (the
    trainer's timer) and shuts it down however the loop ends; ``collector`` meanwhile (for
    ``update_policy_weights_``); ``shutdown()`` ends it early (a run's failure path)."""

    def __init__(self) -> None:
        self.collector: Any = None

    def batches(
        self,
        make_collector: Callable[..., Any],
        frames_per_batch: int,
        remaining: int,
        timed: Callable[[Iterable[TensorDictBase], str], Iterator[TensorDictBase]],
    ) -> Iterator[TensorDictBase]:
        from rlpipe.collectors.factory import env_batches  # the multiprocess and Ray backends

        if not remaining:
            return
        self.collector = make_collector(total_frames=whole_batches(remaining, frames_per_batch))
        try:
            yield from timed(env_batches(self.collector), "collect")
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        collector, self.collector = self.collector, None
        if collector is not None:
            collector.shutdown()
