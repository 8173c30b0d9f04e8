"""Where collection runs: on this machine, or in Ray actors through TorchRL's Ray backend.

``--collector-backend ray`` builds ``Collector(..., backend="ray")`` (TorchRL's ``RayCollector``):
each collector worker is a Ray actor with its own environments and a copy of the policy, the
learner stays in this process, batches come back as TensorDicts through Ray's object store and
weights go out by TorchRL's ``RayWeightSyncScheme``. Without ``--ray-address`` a local Ray
instance sized to this machine is started (and stopped at the end); ``--ray-address auto`` or
``host:port`` joins a running cluster, whose nodes then host the workers.

Ray is optional: ``pip install -e ".[distributed]"``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from tensordict import TensorDictBase
from torchrl.collectors import BaseCollector, Collector, MultiAsyncCollector

import envs
from rlpipe.config import env_kwargs
from rlpipe.options import OptionError, RunError, check_range, flag
from rlpipe.workerserver import worker_context

RAY_MISSING = '--collector-backend ray needs Ray: pip install -e ".[distributed]"'


@dataclass
class CollectorBackendOptions:
    collector_backend: Literal["process", "ray"] = "process"
    """process: collect on this machine; ray: collector workers are Ray actors (TorchRL's Ray
    backend), on a local Ray instance or the cluster at --ray-address."""
    ray_address: str | None = None
    """Ray cluster to join: auto, or the head's host:port (default: start a local instance)."""
    ray_cpus_per_worker: float = 1.0
    """CPUs Ray reserves for each collector actor."""


@dataclass
class RayWorkersOption:
    ray_workers: int = 2
    """Ray collector actors with --collector-backend ray; --num-envs is split among them."""


_RAY_DEFAULTS = {
    field.name: field.default
    for options in (CollectorBackendOptions, RayWorkersOption)
    for field in dataclasses.fields(options)
    if field.name.startswith("ray_")
}
"""The ``--ray-*`` options' defaults: any other value is refused with the process backend."""


def worker_seed(cfg: Any, rank: int, generation: int = 0) -> int:
    """The seed of collector worker ``rank``'s envs: ``--seed + 1000 (rank + 1)``, plus
    ``1_000_003 generation`` for the ``generation``-th replacement of the workers, so that a
    replaced worker does not replay the episodes its predecessor began with."""
    return int(cfg.seed) + 1000 * (rank + 1) + 1_000_003 * generation


def have_ray() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def check_backend(cfg: CollectorBackendOptions, actors: int | None = None) -> None:
    """Fail on a bad backend option, or on ``ray`` without Ray installed. ``actors``: how many
    collector actors the recipe starts (default ``--ray-workers``)."""
    if cfg.collector_backend not in ("process", "ray"):
        raise OptionError(
            f"--collector-backend must be process or ray, got {cfg.collector_backend!r}"
        )
    workers = getattr(cfg, "ray_workers", 1)
    if workers < 1:
        raise OptionError(f"--ray-workers must be >= 1, got {workers}")
    check_range("ray_cpus_per_worker", cfg.ray_cpus_per_worker, low=0.0, low_open=True)
    if cfg.collector_backend == "process":
        for name, default in _RAY_DEFAULTS.items():
            value = getattr(cfg, name, default)
            if value != default:
                raise OptionError(f"{flag(name)} {value} applies to --collector-backend ray only")
        return
    device = getattr(cfg, "device", "cpu")
    if device != "cpu":
        raise OptionError(
            f"--device {device} with --collector-backend ray: the Ray workers and "
            "the weights they receive are on the CPU; run the learner with --device cpu"
        )
    num_envs = getattr(cfg, "num_envs", None)
    if num_envs is not None and num_envs % workers:
        raise OptionError(
            f"--num-envs {num_envs} must be a multiple of --ray-workers {workers}: each Ray "
            "worker steps the same number of envs"
        )
    actors = workers if actors is None else actors
    cpus = os.cpu_count() or 1
    if cfg.ray_address is None and actors * cfg.ray_cpus_per_worker > cpus:
        raise OptionError(
            f"{actors} Ray workers x --ray-cpus-per-worker {cfg.ray_cpus_per_worker:g} need more "
            f"than the local instance's {cpus} CPUs, and would wait for them for ever; lower "
            "--ray-cpus-per-worker or the number of workers"
        )
    if not have_ray():
        raise OptionError(RAY_MISSING)


def ray_init_config(cfg: CollectorBackendOptions) -> dict[str, Any]:
    """``ray.init`` arguments: join ``--ray-address``, or start a local instance on every CPU."""
    config: dict[str, Any] = {
        "include_dashboard": False,
        "logging_level": "warning",
        "log_to_driver": False,
    }
    if cfg.ray_address is None:
        config["num_cpus"] = os.cpu_count() or 1
    else:
        config["address"] = cfg.ray_address
    return config


def ray_collector(
    cfg: CollectorBackendOptions,
    env_fns: Sequence[Callable[[], Any]],
    policy: Any,
    *,
    frames_per_batch: int,
    total_frames: int,
    sync: bool,
    update_after_each_batch: bool = True,
) -> BaseCollector:
    """TorchRL's Ray collector with one actor per env constructor.

    Without ``sync`` batches come first-ready, first-served, ``frames_per_batch`` each; with
    it every actor collects ``frames_per_batch / actors`` and the batches are stacked (a leading
    worker dimension). With ``update_after_each_batch`` the actor that delivered a batch gets
    the policy's current weights before it collects the next one (the learner has updated in
    between).
    """
    if not have_ray():
        raise OptionError(RAY_MISSING)
    collector = Collector(
        list(env_fns),
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        backend="ray",
        sync=sync,
        backend_options={
            "ray_init_config": ray_init_config(cfg),
            "remote_configs": {"num_cpus": cfg.ray_cpus_per_worker},
            "update_after_each_batch": update_after_each_batch,
            "collector_kwargs": {"auto_register_policy_transforms": False},
        },
    )
    collector.update_policy_weights_()
    return collector


class WorkerDied(RunError):
    """A collector worker (process or Ray actor) ended unexpectedly and the run cannot go on."""


ON_CPU: dict[str, str] = {"env_device": "cpu", "policy_device": "cpu", "storing_device": "cpu"}
"""A TorchRL collector's devices, all named: left unnamed, the collector casts each step's
TensorDict to the device it is already on."""


def async_collector(
    env_fns: Sequence[Callable[[], Any]], policy: Any, *, frames_per_batch: int, total_frames: int
) -> MultiAsyncCollector:
    """TorchRL's ``MultiAsyncCollector``, one worker process per env constructor, started the
    ``worker_context`` way, its devices ``ON_CPU``; a worker that dies before it reports ready
    raises ``WorkerDied``."""
    worker_context()
    try:
        return MultiAsyncCollector(
            list(env_fns),
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            auto_register_policy_transforms=False,
            **ON_CPU,
        )
    except RuntimeError as error:
        # TorchRL raises RuntimeError from the EOFError of a worker's closed pipe when a
        # worker dies before it reports ready (it has shut the others down by then).
        if isinstance(error.__cause__, EOFError):
            raise WorkerDied("a collector worker died while starting") from error
        raise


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


def ray_worker_envs(cfg: Any, num_envs: int, workers: int) -> list[Callable[[], Any]]:
    """Constructors of ``workers`` batches of ``num_envs / workers`` training envs, seeded
    apart from each other (``worker_seed``)."""
    return [
        functools.partial(
            envs.make_env,
            cfg.env,
            num_envs=num_envs // workers,
            seed=worker_seed(cfg, rank),
            **env_kwargs(cfg),
        )
        for rank in range(workers)
    ]


def make_collector(
    cfg: Any, env: Any, policy: Any, *, frames_per_batch: int, total_frames: int
) -> BaseCollector:
    """A recipe's collector: TorchRL's ``Collector`` on ``env`` in this process, or
    (``--collector-backend ray``) a synchronous Ray collector whose ``--ray-workers`` actors each
    step ``--num-envs / --ray-workers`` envs and receive the weights before every batch.
    Iterate it through ``env_batches``."""
    if cfg.collector_backend == "ray":
        return ray_collector(
            cfg,
            ray_worker_envs(cfg, cfg.num_envs, cfg.ray_workers),
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            sync=True,
        )
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        env_device="cpu",
        policy_device=cfg.device,
        storing_device=cfg.device,
        auto_register_policy_transforms=False,
    )


def env_batches(collector: Any) -> Iterator[TensorDictBase]:
    """The collector's batches as ``[envs, time]``: a synchronous Ray collector stacks one
    ``[envs / workers, time]`` batch per worker. A dead Ray worker raises ``WorkerDied``."""
    try:
        for batch in collector:
            yield batch.reshape(-1, batch.shape[-1]) if batch.ndim > 2 else batch
    except Exception as error:
        if is_ray_worker_death(error):
            raise WorkerDied(f"a Ray collector worker died: {error}") from error
        raise


def is_ray_worker_death(error: BaseException) -> bool:
    """Whether ``error`` is Ray's report that a worker actor or its process died."""
    if not have_ray():
        return False
    from ray import exceptions

    return isinstance(error, exceptions.RayActorError | exceptions.WorkerCrashedError)
