"""Hogwild training's machinery (Recht et al. 2011; Mnih et al. 2016's A3C): the counters the
workers report through in shared memory, and ``train_hogwild``, which starts the workers,
replaces any that dies and turns their counts into the learner's steps. The worker's own loop
(the algorithm) is the recipe's."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase

from rlpipe.collectors.rollout import finished_returns
from rlpipe.processes.workers import START_FAILURES, Restarts, WorkerPool
from rlpipe.trainer import Collected, Trainer


@dataclass
class WorkerCounts:
    """What hogwild workers report to their learner, in shared memory, each slot written by one
    process only, so a worker killed at any instruction leaves nothing locked: per-worker frames
    and updates (``counts[rank] = (frames, updates)``), the mean return of the episodes each
    worker finished last (``returns[rank]``, NaN until it finishes one) and the seconds each
    spent collecting and updating (``seconds[rank]``); the learner writes the best evaluation
    return so far (``best_return``, which a learning-rate schedule may read). Workers ``add``
    each batch with its times; the learner reads ``frames()`` (from ``start_frames``, a resumed
    run's), ``take()`` what came since its last call, and ``times()``."""

    counts: torch.Tensor
    returns: torch.Tensor
    seconds: torch.Tensor
    best_return: torch.Tensor
    start_frames: int
    taken: torch.Tensor = dataclasses.field(
        init=False, default_factory=lambda: torch.zeros(2, dtype=torch.int64)
    )

    @classmethod
    def create(cls, workers: int, start_frames: int = 0) -> WorkerCounts:
        return cls(
            counts=torch.zeros(workers, 2, dtype=torch.int64).share_memory_(),
            returns=torch.full((workers,), float("nan"), dtype=torch.float64).share_memory_(),
            seconds=torch.zeros(workers, 2, dtype=torch.float64).share_memory_(),
            best_return=torch.tensor(-math.inf, dtype=torch.float64).share_memory_(),
            start_frames=start_frames,
        )

    def add(
        self, rank: int, batch: TensorDictBase, seconds: tuple[float, float], updates: int = 1
    ) -> None:
        """In worker ``rank``: count ``batch``'s frames and ``updates``, note its returns, and
        add the ``seconds`` spent collecting it and updating on it."""
        self.counts[rank, 1] += updates
        self.counts[rank, 0] += batch.numel()
        returns = finished_returns(batch)
        if returns.numel():
            self.returns[rank] = returns.double().mean()
        self.seconds[rank, 0] += seconds[0]
        self.seconds[rank, 1] += seconds[1]

    def frames(self) -> int:
        return self.start_frames + int(self.counts[:, 0].sum())

    def take(self) -> tuple[int, int, list[float]]:
        """In the learner: frames and updates since the last ``take``, and each worker's last
        mean return (those that have one)."""
        now = self.counts.sum(0)
        frames, updates = (int(x) for x in now - self.taken)
        self.taken = now
        return frames, updates, [r for r in self.returns.tolist() if not math.isnan(r)]

    def times(self) -> dict[str, float]:
        """Seconds a worker spent collecting and updating, the mean over the worker slots:
        ``time_collect_s`` and ``time_update_s``, as the single-process recipes' summaries
        give their loop's."""
        collect, update = (float(x) for x in self.seconds.mean(0))
        return {"time_collect_s": collect, "time_update_s": update}


POLL_S = 0.05
"""How often the learner counts what the workers report (its progress bar, logs, evaluations
and checkpoints follow the counts): often enough that the first frames show at once."""


def train_hogwild(
    trainer: Trainer,
    worker: Callable[..., None],
    args: tuple[Any, ...],
    counts: WorkerCounts,
    *,
    workers: int,
    max_restarts: int,
    seed: Callable[[int, int], int],
    version: torch.Tensor | None = None,
    metrics: Callable[[], dict[str, float]] | None = None,
) -> None:
    """Run ``workers`` processes of ``worker(*args, rank=, generation=, stop=)`` (``WorkerPool``)
    until the trainer's budget is spent, every ``POLL_S`` stepping the trainer by what they report
    to ``counts`` (and logging ``metrics()`` when due); ``version`` (the shared model's) is the
    update count its weights come from. A worker that dies, or a pool that
    cannot start one (its forkserver killed, say), is replaced, counted against
    ``max_restarts``; past it the run stops with ``WorkerDied``."""

    def count() -> None:
        frames, updates, returns = counts.take()
        if version is not None:
            version.fill_(trainer.updates + updates)
        logged = None
        if trainer.log_due:
            logged = {"train/updates": float(trainer.updates + updates)}
            if metrics is not None:
                logged.update(metrics())
        trainer.step(Collected(frames, returns), logged, updates=updates)
        counts.best_return.fill_(trainer.best_return)

    counts.best_return.fill_(trainer.best_return)
    restarts = Restarts(trainer, max_restarts)
    generation: int | None = restarts.count
    pool = WorkerPool(worker, args, workers=workers, seed=seed)
    try:
        while trainer.remaining:
            try:
                if generation is not None:
                    pool.start_all(generation)
                    generation = None
                for rank, exit_code in pool.ended(timeout=POLL_S):
                    died = f"hogwild worker {rank} died (exit code {exit_code})"
                    pool.start(rank, restarts.record(died))
            except START_FAILURES as error:
                pool.kill_all()
                died = f"a hogwild worker could not be started ({type(error).__name__}: {error})"
                generation = restarts.record(died)
            count()
    finally:
        pool.close()
    count()
