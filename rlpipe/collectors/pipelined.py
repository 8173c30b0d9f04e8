"""``PipelinedCollector``: one worker process collects the next batch while the learner is still
learning on the last one."""

from __future__ import annotations

import contextlib
import multiprocessing.connection
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from rlpipe.collectors.rollout import local_collector
from rlpipe.processes.workers import PolicyWorker


def _collect_pipelined(
    policy: TensorDictModuleBase,
    load: Callable[[int], None],
    conn: multiprocessing.connection.Connection,
    *,
    make_env: Callable[[], EnvBase],
    frames_per_batch: int,
    total_frames: int,
    seed: int,
) -> None:
    """``PipelinedCollector``'s worker: batch ``k`` into slot ``k % 2``, collected with the
    ``k``-th weights the learner sent (in buffer ``k % 2``)."""
    torch.manual_seed(seed)
    load(conn.recv() % 2)
    collector = local_collector(
        make_env(), policy, frames_per_batch=frames_per_batch, total_frames=total_frames
    )
    slots: list[TensorDictBase] = []
    for k, batch in enumerate(collector):
        if not slots:
            slots = [batch.clone().share_memory_() for _ in range(2)]
            conn.send(("slots", slots))
        slots[k % 2].update_(batch)
        conn.send(("batch", k))
        if collector.frames < total_frames:
            load(conn.recv() % 2)


class PipelinedCollector:
    """A worker process that collects the next batch while the learner is still learning on the
    last one.

    Batch ``k + 1`` is collected with the weights the learner sends during its update on batch
    ``k``, by calling ``update_policy_weights_()`` (PPO does halfway through its epochs): from
    then on the worker collects while the learner finishes its update, and the batch is that
    part of an update behind the weights that learn on it. A learner that never calls it sends
    its weights when it asks for the next batch, and waits for the whole batch (no overlap).
    Each side waits only on the other's data, so the batches are the same on every run of a
    seed. Batches come through two shared-memory slots and weights through two shared-memory
    copies of the policy's parameters, which the data dependencies keep from being written
    while read: the weights for batch ``k + 2`` are sent after batch ``k + 1`` has come, and
    batch ``k + 2`` is written after its weights came, after batch ``k`` was copied out.

    The worker runs ``local_collector(make_env(), policy)`` on the CPU (a ``RolloutCollector``
    on the MuJoCo cart-pole and CartPole-v1), seeding torch with ``seed``; it is started the
    ``worker_context`` way (a ``PolicyWorker``) and ends with the learner. Batches are delivered on
    ``device``. TorchRL's interface: iterate it, ``update_policy_weights_()``, ``shutdown()``.
    A worker that dies or raises ends the iteration with ``WorkerDied``.
    """

    def __init__(
        self,
        make_env: Callable[[], EnvBase],
        policy: TensorDictModuleBase,
        *,
        frames_per_batch: int,
        total_frames: int,
        device: torch.device | str = "cpu",
        seed: int = 0,
        threads: int = 1,
    ) -> None:
        if total_frames < 1:
            raise ValueError(f"total_frames must be >= 1, got {total_frames}")
        self.policy, self.device = policy, torch.device(device)
        self.worker = PolicyWorker(
            "collector worker",
            _collect_pipelined,
            policy,
            copies=2,
            threads=threads,
            make_env=make_env,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            seed=seed,
        )
        self.process = self.worker.process
        self._sent, self.frames, self.total_frames = 0, 0, total_frames
        self._frames_per_batch = frames_per_batch
        self._slots: list[TensorDictBase] = []

    def __iter__(self) -> Iterator[TensorDictBase]:
        while self.frames < self.total_frames:
            self.update_policy_weights_()
            kind, value = self.worker.receive()
            if kind == "slots":
                self._slots = value
                kind, value = self.worker.receive()
            slot = self._slots[value % 2]
            self.frames += slot.numel()
            yield slot.clone() if self.device.type == "cpu" else slot.to(self.device)

    def update_policy_weights_(self, *args: Any, **kwargs: Any) -> None:
        """Send the policy's current weights for the next batch, which the worker then starts;
        once per batch (a second call before the next batch has come does nothing)."""
        if self._sent > self.frames // self._frames_per_batch or self.frames >= self.total_frames:
            return
        self.worker.push(self._sent % 2)
        with contextlib.suppress(ConnectionError):
            self.worker.conn.send(self._sent)
        self._sent += 1

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop the worker (``PolicyWorker.close``)."""
        self.worker.close(timeout)
