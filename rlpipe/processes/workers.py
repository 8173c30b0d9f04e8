"""Worker processes and their supervision: starting one with a pipe to the learner, receiving its
messages, stopping it; a worker that acts with a copy of the learner's policy
(``PolicyWorker``); a pool of ranked workers that the learner replaces when one dies; a watchdog
that turns a collector worker's death into ``WorkerDied``; ``supervise``, which restarts a
collector whose workers died. Every worker starts from ``rlpipe.processes.forkserver`` and ends
with its learner."""

from __future__ import annotations

import contextlib
import copy
import multiprocessing.connection
import os
import signal
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

import torch
from tensordict import TensorDict, TensorDictBase

from rlpipe.checkpoint import seed_everything
from rlpipe.options import RunError
from rlpipe.processes.forkserver import exit_with, worker_context


class WorkerDied(RunError):
    """A collector worker (process or Ray actor) ended unexpectedly and the run cannot go on."""


def process_alive(process: Any) -> bool:
    """``process.is_alive()``, False for a process object TorchRL has already closed."""
    try:
        return bool(process.is_alive())
    except ValueError:
        return False


def exit_code(process: Any) -> int | str:
    """``process.exitcode``, or "unknown" once TorchRL has closed the process object (it does
    when its own check finds a dead worker first)."""
    try:
        return int(process.exitcode)
    except (ValueError, TypeError):
        return "unknown"


class Watchdog:
    """Interrupts the main thread with ``WorkerDied`` when a collector worker process ends.

    TorchRL 0.14.1's weight push waits for every worker's acknowledgement without a timeout,
    so a dead worker would hang the learner; a signal (SIGUSR1) to the main thread breaks that
    wait. Build it in the main thread; ``stop()`` restores SIGUSR1's previous handler.
    """

    def __init__(self, processes: Sequence[Any]) -> None:
        self.processes, self.dead = list(processes), ""
        self._stopping = threading.Event()
        self._main = threading.main_thread().ident
        self._previous = signal.signal(signal.SIGUSR1, self._raise)
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _raise(self, signum: int, frame: object) -> None:
        raise WorkerDied(self.dead or "a collector worker died")

    def check(self) -> str:
        """Which worker has ended, and its exit code ("" while all live)."""
        for index, process in enumerate(self.processes):
            if not self.dead and not process_alive(process):
                self.dead = f"collector worker {index} died (exit code {exit_code(process)})"
        return self.dead

    def _watch(self) -> None:
        while not self._stopping.wait(0.5):
            if self.check():
                assert self._main is not None
                signal.pthread_kill(self._main, signal.SIGUSR1)
                return

    def stop(self) -> None:
        self._stopping.set()
        self._thread.join()
        signal.signal(signal.SIGUSR1, self._previous)

    def kill_survivors(self) -> None:
        """SIGKILL the workers still alive (after one died, TorchRL's shutdown would wait on
        the dead one's pipe for each of them)."""
        for process in self.processes:
            if process_alive(process):
                process.kill()


START_FAILURES: tuple[type[BaseException], ...] = (EOFError, OSError)
"""What starting a worker raises when the machinery under it fails (the forkserver killed while
it forks, a pipe that ends): a worker death, not the end of the run."""


def _prologue(learner: int, *, threads: int, niceness: int = 0) -> None:
    """Every worker's first steps: end with the ``learner``, leave Ctrl-C to it (it stops its
    workers), a priority lower by ``niceness``, ``threads`` torch threads."""
    exit_with(learner)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if niceness:
        os.nice(niceness)
    torch.set_num_threads(threads)


def _worker_main(
    target: Callable[..., None],
    args: tuple[Any, ...],
    *,
    seed: int,
    learner: int,
    **kwargs: Any,
) -> None:
    """A pool worker: the ``_prologue`` with one torch thread, every RNG seeded with ``seed``;
    then ``target``."""
    _prologue(learner, threads=1)
    seed_everything(seed)
    target(*args, **kwargs)


class WorkerPool:
    """One daemonic process per rank running ``target(*args, rank=, generation=, stop=)``
    after ``_worker_main``'s prologue (seeded with ``seed(rank, generation)``), started the
    ``worker_context`` way: ``generation`` counts the workers replaced before it, ``stop`` is an
    event that asks every worker to end. ``start_all(generation)`` starts every rank,
    ``start(rank, generation)`` one replacement; ``ended(timeout)`` waits up to ``timeout`` s
    for any worker to end and returns ``(rank, exit code)`` of those that have; ``close()``
    sets ``stop``, joins each worker for up to 10 s and kills those still running."""

    def __init__(
        self,
        target: Callable[..., None],
        args: tuple[Any, ...],
        *,
        workers: int,
        seed: Callable[[int, int], int],
    ) -> None:
        self._ctx: Any = worker_context()
        self.stop = self._ctx.Event()
        self._target, self._args, self._seed = target, args, seed
        self.processes: list[Any] = [None] * workers

    def start_all(self, generation: int) -> None:
        for rank in range(len(self.processes)):
            self.start(rank, generation)

    def start(self, rank: int, generation: int) -> None:
        kwargs = {
            "rank": rank,
            "generation": generation,
            "stop": self.stop,
            "learner": os.getpid(),
            "seed": self._seed(rank, generation),
        }
        process = self._ctx.Process(
            target=_worker_main, args=(self._target, self._args), kwargs=kwargs, daemon=True
        )
        process.start()
        self.processes[rank] = process

    def _started(self) -> list[Any]:
        return [p for p in self.processes if p is not None]

    def ended(self, timeout: float) -> list[tuple[int, int | None]]:
        """Wait up to ``timeout`` s; the ``(rank, exit code)`` of the workers that have ended.
        A worker whose forkserver died reads as ended (exit code 255) though it may still run:
        it is killed, so that its replacement is the rank's only process."""
        multiprocessing.connection.wait([p.sentinel for p in self._started()], timeout=timeout)
        ended = [
            (rank, p.exitcode)
            for rank, p in enumerate(self.processes)
            if p is not None and p.exitcode is not None
        ]
        for rank, _ in ended:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.processes[rank].pid, signal.SIGKILL)
        return ended

    def kill_all(self) -> None:
        """SIGKILL every worker (those a dead forkserver left running too) and forget them,
        before the pool is started again."""
        for process in self._started():
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signal.SIGKILL)
            process.join()
        self.processes = [None] * len(self.processes)

    def close(self, timeout: float = 10.0) -> None:
        self.stop.set()
        for process in self._started():
            process.join(timeout=timeout)
            if process.is_alive():
                process.kill()


def shared_weights(module: torch.nn.Module) -> TensorDictBase:
    """A copy of ``module``'s parameters and buffers, on the CPU, in shared memory: how the
    learner hands weights to a worker process."""
    return TensorDict.from_module(module).data.cpu().clone().share_memory_()


@contextlib.contextmanager
def reporting_errors(conn: multiprocessing.connection.Connection) -> Iterator[None]:
    """A worker's body: the learner gone (its end of ``conn`` closed) ends it quietly, any other
    error is sent to the learner as ``("error", traceback)`` (``receive`` raises it there)."""
    try:
        yield
    except (EOFError, ConnectionError, KeyboardInterrupt):
        return
    except BaseException:
        conn.send(("error", traceback.format_exc()))


def receive(
    conn: multiprocessing.connection.Connection, process: Any, name: str
) -> tuple[str, Any]:
    """The next message from the worker ``process`` (called ``name`` in errors) on ``conn``;
    ``WorkerDied`` if it ended first or sent an error."""
    ready = multiprocessing.connection.wait([conn, process.sentinel])
    if conn in ready:
        with contextlib.suppress(EOFError, ConnectionError):
            kind, value = conn.recv()
            if kind == "error":
                raise WorkerDied(f"the {name} raised:\n{value}")
            return kind, value
    process.join(1.0)
    raise WorkerDied(f"the {name} died (exit code {exit_code(process)})")


def start_worker(
    name: str, target: Callable[..., None], *args: Any, **kwargs: Any
) -> tuple[multiprocessing.connection.Connection, Any]:
    """A daemonic worker process ``name`` running ``target(learner_pid, *args, conn,
    **kwargs)``, started the ``worker_context`` way; returns this side's end of ``conn`` and
    the process. ``target`` should call ``exit_with(learner_pid)`` first."""
    context: Any = worker_context()
    conn, child = context.Pipe()
    process = context.Process(
        target=target, args=(os.getpid(), *args, child), kwargs=kwargs, daemon=True, name=name
    )
    process.start()
    child.close()
    return conn, process


def stop_worker(
    conn: multiprocessing.connection.Connection, process: Any, timeout: float = 10.0
) -> None:
    """Close ``conn`` (the worker ends at its end-of-file) and wait for ``process``; kill it if
    it is still running after ``timeout`` seconds."""
    conn.close()
    process.join(timeout)
    if process.is_alive():
        process.kill()
        process.join()


class Supervised(Protocol):
    """What a supervisor needs of the trainer: the frames still to collect, the counters a
    checkpoint keeps, and its log."""

    @property
    def remaining(self) -> int: ...

    counters: dict[str, float]

    def log(self, metrics: dict[str, float]) -> None: ...


class Restarts:
    """The replacements of dead workers that a supervisor makes, counted against
    ``max_restarts``: the count is the trainer's ``counters["worker_restarts"]`` (checkpointed
    with the run, so a resumed run goes on counting), each logged as ``train/worker_restarts``
    and printed. ``record(died)`` counts one and returns the new count (the replacement's
    generation), or raises ``WorkerDied`` once ``max_restarts`` are used."""

    def __init__(self, trainer: Supervised, max_restarts: int) -> None:
        self.trainer, self.max_restarts = trainer, max_restarts

    @property
    def count(self) -> int:
        return int(self.trainer.counters.get("worker_restarts", 0))

    def record(self, died: str) -> int:
        used = self.count
        if used >= self.max_restarts:
            raise WorkerDied(f"{died}; {used} of --max-restarts {self.max_restarts} used")
        self.trainer.counters["worker_restarts"] = used + 1
        self.trainer.log({"train/worker_restarts": used + 1})
        print(
            f"{died}; replacing it ({used + 1} of --max-restarts {self.max_restarts})", flush=True
        )
        return used + 1


def supervise(
    trainer: Supervised,
    max_restarts: int,
    start: Callable[[int], contextlib.AbstractContextManager[Any]],
    learn: Callable[[Any], None],
) -> None:
    """Train until the budget is spent: ``learn(collector)`` on ``start(generation)``'s
    collector, a context manager whose workers are replaced by a new one whenever one dies or
    the machinery under them fails (``WorkerDied`` or ``START_FAILURES``), counted against
    ``max_restarts`` (``Restarts``). TorchRL's collectors cannot restart one worker, so the
    whole collector starts again, from the learner's current weights."""
    restarts = Restarts(trainer, max_restarts)
    while trainer.remaining:
        try:
            with start(restarts.count) as collector:
                learn(collector)
        except WorkerDied as died:
            restarts.record(str(died))
        except START_FAILURES as error:
            restarts.record(f"the collector's workers failed ({type(error).__name__}: {error})")


def _policy_worker_main(
    learner: int,
    target: Callable[..., None],
    policy: Any,
    weights: list[TensorDictBase],
    conn: multiprocessing.connection.Connection,
    *,
    threads: int,
    niceness: int,
    kwargs: dict[str, Any],
) -> None:
    """A ``PolicyWorker``: the ``_prologue``, then ``target(policy, load, conn, **kwargs)``,
    whose ``load(i)`` copies the weights in buffer ``i`` into ``policy``, with its errors sent
    to the learner."""
    _prologue(learner, threads=threads, niceness=niceness)
    params = TensorDict.from_module(policy).data

    def load(slot: int) -> None:
        params.update_(weights[slot])

    with reporting_errors(conn):
        target(policy, load, conn, **kwargs)


class PolicyWorker:
    """A worker process that acts with a copy of ``policy`` (``target``, run after
    ``_policy_worker_main``'s prologue): the learner writes the policy's current weights into
    one of ``copies`` shared-memory buffers (``push(i)``) and tells the worker which to load,
    over ``conn``; ``receive()`` is the worker's next message (``WorkerDied`` if it died or
    raised), ``close()`` stops it. What pipelined collection and background evaluation
    share."""

    def __init__(
        self,
        name: str,
        target: Callable[..., None],
        policy: Any,
        *,
        copies: int = 1,
        threads: int = 1,
        niceness: int = 0,
        **kwargs: Any,
    ) -> None:
        self.name = name
        self._params = TensorDict.from_module(policy)
        self._weights = [shared_weights(policy) for _ in range(copies)]
        self.conn, self.process = start_worker(
            name,
            _policy_worker_main,
            target,
            copy.deepcopy(policy).cpu(),
            self._weights,
            threads=threads,
            niceness=niceness,
            kwargs=kwargs,
        )

    def push(self, slot: int = 0) -> None:
        self._weights[slot].update_(self._params.data)

    def receive(self) -> tuple[str, Any]:
        return receive(self.conn, self.process, self.name)

    def close(self, timeout: float = 10.0) -> None:
        stop_worker(self.conn, self.process, timeout)
