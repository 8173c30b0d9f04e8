"""Where collection runs, chosen by ``--collector-backend``: in this process (``local_collector``:
a ``RolloutCollector`` where the env steps on plain tensors, else TorchRL's ``Collector``), in a
``PipelinedCollector``'s worker process, in worker processes that deliver batches first-ready,
first-served (``async_workers``: TorchRL's ``MultiAsyncCollector``), or in Ray actors
(``rlpipe.collectors.ray``). Every one has TorchRL's interface: iterate it,
``update_policy_weights_()``, ``shutdown()``."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector, MultiAsyncCollector
from torchrl.weight_update import SharedMemWeightSyncScheme

from rlpipe.collectors.pipelined import PipelinedCollector
from rlpipe.collectors.ray import ray_collector, ray_worker_death, ray_worker_envs
from rlpipe.collectors.rollout import RolloutCollector, local_collector
from rlpipe.config import CollectorBackendOptions
from rlpipe.processes.forkserver import worker_context
from rlpipe.processes.workers import Watchdog, WorkerDied
from rlpipe.run_envs import make_run_env

ON_CPU: dict[str, str] = {"env_device": "cpu", "policy_device": "cpu", "storing_device": "cpu"}
"""A TorchRL collector's devices, all named: left unnamed, the collector casts each step's
TensorDict to the device it is already on."""


def async_collector(
    env_fns: Sequence[Callable[[], Any]], policy: Any, *, frames_per_batch: int, total_frames: int
) -> MultiAsyncCollector:
    """TorchRL's ``MultiAsyncCollector``, one worker process per env constructor, started the
    ``worker_context`` way, its devices ``ON_CPU``; a worker that dies before it reports ready
    raises ``WorkerDied``. The workers act with ``policy``'s parameters in shared memory, read in
    place (``atomic=False``), so an optimizer step reaches them without a push: TorchRL 0.15's
    default, which 0.16 turns to private copies that only a push refreshes. A start that fails
    leaves ``policy`` with its own parameters: TorchRL 0.14.1 swaps them for meta tensors while
    it starts the workers and, when starting one fails, does not swap them back
    (``tests/test_a3c.py``, the forkserver killed while it starts), which would leave the
    learner's networks without data."""
    worker_context()
    own = _tensors_of(policy)
    try:
        return MultiAsyncCollector(
            list(env_fns),
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            auto_register_policy_transforms=False,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=False)},
            **ON_CPU,
        )
    except BaseException as error:
        _put_back(policy, own)
        # TorchRL raises RuntimeError from the EOFError of a worker's closed pipe when a
        # worker dies before it reports ready (it has shut the others down by then).
        if isinstance(error, RuntimeError) and isinstance(error.__cause__, EOFError):
            raise WorkerDied("a collector worker died while starting") from error
        raise


def _tensors_of(module: nn.Module) -> dict[str, torch.Tensor]:
    """``module``'s parameters and buffers by name, each name of a shared one included."""
    return {
        **dict(module.named_parameters(remove_duplicate=False)),
        **dict(module.named_buffers(remove_duplicate=False)),
    }


def _put_back(module: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """Give ``module`` back the very tensors ``_tensors_of`` took: the optimizer and the other
    modules that share them hold these objects, so a copy with the same values would be cut
    off from both (``TensorDict.to_module`` puts copies where TorchRL has left meta tensors)."""
    for name, tensor in tensors.items():
        owner, _, attribute = name.rpartition(".")
        submodule = module.get_submodule(owner)
        if isinstance(tensor, nn.Parameter):
            submodule._parameters[attribute] = tensor
        else:
            submodule._buffers[attribute] = tensor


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
