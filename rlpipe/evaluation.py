"""Evaluation of the deterministic policy: ``evaluate`` (its mean return on a batch of envs, in
this process) and ``EvalWorker`` (the same in a worker process of its own, on the policy's
latest weights, while the learner goes on)."""

from __future__ import annotations

import multiprocessing.connection
from collections.abc import Callable
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rlpipe.collectors.rollout import RolloutCollector, tensor_env
from rlpipe.workers import PolicyWorker


def evaluate(
    policy: TensorDictModuleBase,
    env: EnvBase,
    *,
    max_steps: int,
    episodes: int | None = None,
    tensor_path: bool = True,
) -> tuple[float, float]:
    """Mean and standard deviation of the deterministic policy's episode returns.

    ``env`` holds a batch of envs, and each rollout counts each env's first episode; rollouts
    are repeated until ``episodes`` returns are in (default: one rollout, one episode per env).
    Episodes still running after ``max_steps`` count with their return so far. Where the env
    steps on plain tensors the returns are a ``RolloutCollector``'s ``first_returns()`` (the
    same values as TorchRL's ``env.rollout``, several times faster, no step stored);
    ``tensor_path=False``, or a policy that is a plain callable on TensorDicts, takes TorchRL's
    rollout.
    """
    wanted = env.batch_size.numel() if episodes is None else episodes
    found: list[torch.Tensor] = []
    fast = tensor_path and tensor_env(env) is not None and isinstance(policy, TensorDictModuleBase)
    while sum(len(e) for e in found) < wanted:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            if fast:
                collector = RolloutCollector(
                    env,
                    policy,
                    frames_per_batch=env.batch_size.numel() * max_steps,
                    exploration_type=ExplorationType.DETERMINISTIC,
                    device=_device_of(policy),
                )
                found.append(collector.first_returns().reshape(-1))
                continue
            rollout = env.rollout(
                max_steps, policy, break_when_any_done=False, auto_cast_to_device=True
            )
        done = rollout["next", "done"].squeeze(-1)
        returns = rollout["next", "episode_reward"].squeeze(-1)
        first = torch.where(done.any(-1), done.float().argmax(-1), done.shape[-1] - 1)
        found.append(returns.gather(-1, first.unsqueeze(-1)).reshape(-1).double().cpu())
    episode = torch.cat(found)[:wanted]
    std = episode.std(unbiased=False).item() if episode.numel() > 1 else 0.0
    return episode.mean().item(), std


EVAL_NICENESS = 5
"""How much lower than the learner's an evaluation worker's scheduling priority is: on a busy
machine it takes the cores' spare time rather than the learner's."""


def _evaluations(
    policy: TensorDictModuleBase,
    load: Callable[[int], None],
    conn: multiprocessing.connection.Connection,
    *,
    make_env: Callable[[], EnvBase],
    max_steps: int,
) -> None:
    """``EvalWorker``'s process: for each frame count received, ``evaluate`` the weights the
    learner pushed and send back ``("evaluated", (frames, mean, std))``."""
    env = make_env()
    while True:
        frames = conn.recv()
        load(0)
        conn.send(("evaluated", (frames, *evaluate(policy, env, max_steps=max_steps))))


class EvalWorker:
    """Evaluations in a process of their own (a ``PolicyWorker``), on a copy of ``policy`` and
    envs of their own (``make_env()``): ``submit(frames, payload)`` hands it the policy's
    current weights, and ``results()`` gives the ``(frames, mean, std, payload)`` of the
    evaluations that have finished since (``payload``: what the caller kept with it, the state
    to save if it is the best). One runs at a time: ``submit`` waits for the one before
    (``pending``). The process runs at a lower priority (``EVAL_NICENESS``) and ends with the
    learner."""

    def __init__(
        self,
        make_env: Callable[[], EnvBase],
        policy: TensorDictModuleBase,
        *,
        max_steps: int,
        threads: int = 1,
    ) -> None:
        self.worker = PolicyWorker(
            "evaluation worker",
            _evaluations,
            policy,
            threads=threads,
            niceness=EVAL_NICENESS,
            make_env=make_env,
            max_steps=max_steps,
        )
        self.process = self.worker.process
        self.pending: int | None = None
        self._payload: Any = None
        self._done: list[tuple[int, float, float, Any]] = []

    def submit(self, frames: int, payload: Any = None) -> None:
        if self.pending is not None:
            self._take()
        self.worker.push()
        self.worker.conn.send(frames)
        self.pending, self._payload = frames, payload

    def _take(self) -> None:
        _, (frames, mean, std) = self.worker.receive()
        self._done.append((frames, mean, std, self._payload))
        self.pending, self._payload = None, None

    def results(self, *, wait: bool = False) -> list[tuple[int, float, float, Any]]:
        """The evaluations finished since the last call; ``wait``: the pending one too."""
        if self.pending is not None and (wait or self.worker.conn.poll()):
            self._take()
        done, self._done = self._done, []
        return done

    def close(self, timeout: float = 10.0) -> None:
        self.worker.close(timeout)

    def __enter__(self) -> EvalWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _device_of(module: TensorDictModuleBase) -> torch.device:
    """Where ``module``'s parameters are (the CPU for a module without any)."""
    parameter = next(iter(module.parameters()), None)
    return torch.device("cpu") if parameter is None else parameter.device
