"""Where collection runs: in this process on plain tensors (``RolloutCollector``), in worker
processes, or in Ray actors through TorchRL's Ray backend.

``RolloutCollector`` gives the batches TorchRL's ``Collector`` gives over an env that steps on
plain tensors (``envs._batched.TensorStepEnv``: the MuJoCo cart-pole, the batched CartPole-v1),
to the bit, without TorchRL's per-step layers (a TensorDict built, specs checked and keys moved
by ``step_mdp`` every step): on the A3C worker's 16 cart-poles those layers cost more than the
physics (``benchmarks/throughput.py``). ``make_collector`` picks it wherever the env allows.

``--collector-backend ray`` builds ``Collector(..., backend="ray")`` (TorchRL's ``RayCollector``):
each collector worker is a Ray actor with its own environments and a copy of the policy, the
learner stays in this process, batches come back as TensorDicts through Ray's object store and
weights go out by TorchRL's ``RayWeightSyncScheme``. Without ``--ray-address`` a local Ray
instance sized to this machine is started (and stopped at the end); ``--ray-address auto`` or
``host:port`` joins a running cluster, whose nodes then host the workers.

Ray is optional: ``pip install -e ".[distributed]"``.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import math
import multiprocessing.connection
import os
import signal
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import BaseCollector, Collector, MultiAsyncCollector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs._batched import TensorStepEnv
from rlpipe.config import make_run_env
from rlpipe.models import CategoricalSampler
from rlpipe.options import OptionError, RunError, check_range, flag
from rlpipe.workerserver import exit_with, worker_context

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


@dataclass
class CollectorOptions(CollectorBackendOptions, RayWorkersOption):
    """The backend options of a recipe whose one batch of envs the Ray actors split (a2c, ppo,
    dqn); a3c's workers have batches of their own."""


_RAY_DEFAULTS = {
    field.name: field.default
    for options in (CollectorBackendOptions, RayWorkersOption)
    for field in dataclasses.fields(options)
    if field.name.startswith("ray_")
}
"""The ``--ray-*`` options' defaults: any other value is refused with the process backend."""


def have_ray() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def check_backend(
    cfg: CollectorBackendOptions, actors: int | None = None, *, pipelined: bool = False
) -> None:
    """Fail on a bad backend option, or on ``ray`` without Ray installed. ``actors``: how many
    collector actors the recipe starts (default ``--ray-workers``); ``pipelined``: whether the
    recipe can collect with a ``PipelinedCollector`` (``--collector-backend pipelined``)."""
    backends = ("process", "pipelined", "ray") if pipelined else ("process", "ray")
    if cfg.collector_backend not in backends:
        raise OptionError(
            f"--collector-backend must be {', '.join(backends[:-1])} or {backends[-1]}, "
            f"got {cfg.collector_backend!r}"
        )
    workers = getattr(cfg, "ray_workers", 1)
    if workers < 1:
        raise OptionError(f"--ray-workers must be >= 1, got {workers}")
    check_range("ray_cpus_per_worker", cfg.ray_cpus_per_worker, low=0.0, low_open=True)
    if cfg.collector_backend != "ray":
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


@contextlib.contextmanager
def async_workers(
    cfg: CollectorBackendOptions,
    env_fns: Sequence[Callable[[], Any]],
    policy: Any,
    *,
    frames_per_batch: int,
    total_frames: int,
) -> Iterator[BaseCollector]:
    """Worker processes, one per env constructor, whose batches come first-ready,
    first-served: TorchRL's ``MultiAsyncCollector`` (``async_collector``, watched by a
    ``Watchdog``) or, with ``--collector-backend ray``, TorchRL's Ray collector. An error in
    the ``with`` block while a worker is dead leaves it as ``WorkerDied``; on leaving the block
    the workers are shut down (after a death, the survivors are killed first)."""
    on_ray = cfg.collector_backend == "ray"
    collector: Any
    if on_ray:
        collector = ray_collector(
            cfg,
            env_fns,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            sync=False,
        )
    else:
        collector = async_collector(
            env_fns, policy, frames_per_batch=frames_per_batch, total_frames=total_frames
        )
    watchdog = None if on_ray else Watchdog(collector.procs)
    try:
        yield collector
    except Exception as error:
        dead = watchdog.check() if watchdog is not None else ray_worker_death(error, collector)
        if dead:
            raise WorkerDied(dead) from error
        raise
    finally:
        if watchdog is None:
            collector.shutdown(timeout=10)
        else:
            watchdog.stop()
            if watchdog.dead:
                watchdog.kill_survivors()
            collector.shutdown(timeout=10, raise_on_error=False)


def finished_returns(batch: TensorDictBase) -> torch.Tensor:
    """The returns (``("next", "episode_reward")``) of the episodes that end in ``batch``."""
    done = batch.get(("next", "done")).squeeze(-1)
    return batch.get(("next", "episode_reward")).squeeze(-1)[done]


@dataclass
class WorkerCounts:
    """What hogwild workers report to their learner, in shared memory, each slot written by one
    process only, so a worker killed at any instruction leaves nothing locked: per-worker frames
    and updates (``counts[rank] = (frames, updates)``), the mean return of the episodes each
    worker finished last (``returns[rank]``, NaN until it finishes one) and the seconds each
    spent collecting and updating (``seconds[rank]``). Workers ``add`` each batch and
    ``add_seconds`` its times; the learner reads ``frames()`` (from ``start_frames``, a resumed
    run's), ``take()`` what came since its last call, and ``times()``."""

    counts: torch.Tensor
    returns: torch.Tensor
    seconds: torch.Tensor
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
            start_frames=start_frames,
        )

    def add(self, rank: int, batch: TensorDictBase, updates: int = 1) -> None:
        """In worker ``rank``: count ``batch``'s frames and ``updates``, note its returns."""
        self.counts[rank, 1] += updates
        self.counts[rank, 0] += batch.numel()
        returns = finished_returns(batch)
        if returns.numel():
            self.returns[rank] = returns.double().mean()

    def add_seconds(self, rank: int, collecting: float, updating: float) -> None:
        """In worker ``rank``: add the seconds it spent collecting a batch and updating on it."""
        self.seconds[rank, 0] += collecting
        self.seconds[rank, 1] += updating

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


class WorkerPool:
    """One daemonic process per rank running ``target(*args, rank=, generation=, stop=,
    learner=)``, started the ``worker_context`` way: ``generation`` counts the workers
    replaced before it (``env_seed``), ``stop`` is an event that asks every worker to end,
    ``learner`` this process's pid (``rlpipe.workerserver.exit_with``). ``ended(timeout)`` waits
    up to ``timeout`` s for any worker to end and returns ``(rank, exit code)`` of those that
    have; ``start(rank, generation)`` starts a replacement; ``close()`` sets ``stop``, joins
    each worker for up to 10 s and kills those still running."""

    def __init__(
        self, target: Callable[..., None], args: tuple[Any, ...], *, workers: int, generation: int
    ) -> None:
        self._ctx: Any = worker_context()
        self.stop = self._ctx.Event()
        self._target, self._args = target, args
        self.processes: list[Any] = [None] * workers
        for rank in range(workers):
            self.start(rank, generation)

    def start(self, rank: int, generation: int) -> None:
        kwargs = {"rank": rank, "generation": generation, "stop": self.stop, "learner": os.getpid()}
        process = self._ctx.Process(
            target=self._target, args=self._args, kwargs=kwargs, daemon=True
        )
        process.start()
        self.processes[rank] = process

    def ended(self, timeout: float) -> list[tuple[int, int | None]]:
        multiprocessing.connection.wait([p.sentinel for p in self.processes], timeout=timeout)
        return [(r, p.exitcode) for r, p in enumerate(self.processes) if p.exitcode is not None]

    def close(self, timeout: float = 10.0) -> None:
        self.stop.set()
        for process in self.processes:
            process.join(timeout=timeout)
            if process.is_alive():
                process.kill()


def ray_worker_envs(cfg: Any, num_envs: int, workers: int) -> list[Callable[[], Any]]:
    """Constructors of ``workers`` batches of ``num_envs / workers`` training envs, seeded
    apart from each other (``env_seed``)."""
    return [
        functools.partial(make_run_env, cfg, "worker", num_envs // workers, rank=rank)
        for rank in range(workers)
    ]


def tensor_env(env: EnvBase) -> TensorStepEnv | None:
    """The ``TensorStepEnv`` that ``env`` is, or wraps with no transform (as ``envs.make_env``
    gives the MuJoCo cart-pole and CartPole-v1); None where a transform shapes its steps."""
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
                f"RolloutCollector needs an env that steps on plain tensors (the MuJoCo "
                f"cart-pole, CartPole-v1), got {type(env).__name__}; use TorchRL's Collector"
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
        gives (no other entry is built). The collector is spent."""
        root, env = self._root, self.env
        lean = list(self.policy.in_keys) == ["observation"]
        returns = np.full(len(self._traj_ids), np.nan)
        with torch.no_grad(), set_exploration_type(self.exploration_type):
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


def _pipelined_worker(
    learner: int,
    make_env: Callable[[], EnvBase],
    policy: TensorDictModuleBase,
    weights: list[TensorDictBase],
    conn: multiprocessing.connection.Connection,
    *,
    frames_per_batch: int,
    total_frames: int,
    seed: int,
    threads: int,
) -> None:
    """``PipelinedCollector``'s worker: batch ``k`` into slot ``k % 2``, collected with the
    ``k``-th weights the learner sent (in buffer ``k % 2``)."""
    exit_with(learner)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the learner, which stops this
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    params = TensorDict.from_module(policy).data
    with reporting_errors(conn):
        params.update_(weights[conn.recv() % 2])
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
                params.update_(weights[conn.recv() % 2])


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
    ``worker_context`` way and ends with the learner (``exit_with``). Batches are delivered on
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
        self._params = TensorDict.from_module(policy)
        self._weights = [shared_weights(policy) for _ in range(2)]
        self._conn, self.process = start_worker(
            "pipelined-collector",
            _pipelined_worker,
            make_env,
            copy.deepcopy(policy).cpu(),
            self._weights,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            seed=seed,
            threads=threads,
        )
        self._sent, self.frames, self.total_frames = 0, 0, total_frames
        self._frames_per_batch = frames_per_batch
        self._slots: list[TensorDictBase] = []

    def _receive(self) -> tuple[str, Any]:
        return receive(self._conn, self.process, "collector worker")

    def __iter__(self) -> Iterator[TensorDictBase]:
        while self.frames < self.total_frames:
            self.update_policy_weights_()
            kind, value = self._receive()
            if kind == "slots":
                self._slots = value
                kind, value = self._receive()
            slot = self._slots[value % 2]
            self.frames += slot.numel()
            yield slot.clone() if self.device.type == "cpu" else slot.to(self.device)

    def update_policy_weights_(self, *args: Any, **kwargs: Any) -> None:
        """Send the policy's current weights for the next batch, which the worker then starts;
        once per batch (a second call before the next batch has come does nothing)."""
        if self._sent > self.frames // self._frames_per_batch or self.frames >= self.total_frames:
            return
        self._weights[self._sent % 2].update_(self._params.data)
        with contextlib.suppress(ConnectionError):
            self._conn.send(self._sent)
        self._sent += 1

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop the worker (``stop_worker``)."""
        stop_worker(self._conn, self.process, timeout)


def make_collector(
    cfg: Any, env: Any, policy: Any, *, frames_per_batch: int, total_frames: int
) -> BaseCollector | RolloutCollector | PipelinedCollector:
    """A recipe's collector: a ``RolloutCollector`` on ``env`` in this process where the env
    steps on plain tensors, else TorchRL's ``Collector``; with ``--collector-backend pipelined``
    the same in a ``PipelinedCollector``'s worker process, on training envs of its own seeded as
    ``env`` is;
    or (``--collector-backend ray``) a synchronous Ray collector whose ``--ray-workers`` actors
    each step ``--num-envs / --ray-workers`` envs and receive the weights before every batch.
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
    if cfg.collector_backend == "pipelined":
        return PipelinedCollector(
            functools.partial(make_run_env, cfg, "train", int(env.batch_size.numel())),
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            device=cfg.device,
            seed=cfg.seed,
            threads=cfg.threads,
        )
    return local_collector(
        env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames, device=cfg.device
    )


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


def env_batches(collector: Any) -> Iterator[TensorDictBase]:
    """The collector's batches as ``[envs, time]``: a synchronous Ray collector stacks one
    ``[envs / workers, time]`` batch per worker. A dead Ray worker raises ``WorkerDied``."""
    try:
        for batch in collector:
            yield batch.reshape(-1, batch.shape[-1]) if batch.ndim > 2 else batch
    except Exception as error:
        died = ray_worker_death(error, collector)
        if died:
            raise WorkerDied(died) from error
        raise


def is_ray_worker_death(error: BaseException) -> bool:
    """Whether ``error`` is Ray's report that a worker actor or its process died."""
    if not have_ray():
        return False
    from ray import exceptions

    return isinstance(error, exceptions.RayActorError | exceptions.WorkerCrashedError)


def ray_worker_death(error: BaseException, collector: Any, timeout: float = 10.0) -> str:
    """Why ``error``, raised by a Ray ``collector``, means one of its actors died ("" if it
    does not): Ray's own report, or any error while an actor no longer answers. A weight push
    to a killed actor fails first in torch.distributed ("Connection closed by peer"), before
    Ray has noticed the death; an actor still busy with a batch after ``timeout`` s counts as
    alive."""
    if is_ray_worker_death(error):
        return f"a Ray collector worker died: {error}"
    if not have_ray() or not hasattr(collector, "remote_collectors"):
        return ""
    import ray
    from ray import exceptions

    for rank, actor in enumerate(collector.remote_collectors):
        try:
            ray.get(actor.__ray_ready__.remote(), timeout=timeout)
        except exceptions.GetTimeoutError:
            continue
        except Exception as ping_error:
            if is_ray_worker_death(ping_error):
                return f"a Ray collector worker died (actor {rank}: {ping_error}) and {error}"
    return ""
