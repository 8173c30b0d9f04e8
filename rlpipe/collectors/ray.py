"""Collector workers as Ray actors (TorchRL's ``RayCollector``, ``--collector-backend ray``).

Each actor has its own environments and a copy of the policy; the learner stays in this process,
batches come back as TensorDicts through Ray's object store and weights go out by TorchRL's
``RayWeightSyncScheme``. Without ``--ray-address`` a local Ray instance sized to this machine is
started (and stopped at the end); ``--ray-address auto`` or ``host:port`` joins a running
cluster, whose nodes then host the workers. Ray is optional: ``pip install -e ".[distributed]"``.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from datetime import timedelta
from typing import TYPE_CHECKING, Any

from torchrl.collectors import BaseCollector, Collector

from rlpipe.config import RAY_MISSING, have_ray
from rlpipe.options import OptionError
from rlpipe.run_envs import make_run_env

if TYPE_CHECKING:
    from rlpipe.config import CollectorBackendOptions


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


WEIGHT_SYNC_TIMEOUT = timedelta(seconds=300)
"""How long the learner waits for its Ray actors to join the weight sync's process group."""


def patient_weight_sync() -> None:
    """Give TorchRL's Ray weight sync ``WEIGHT_SYNC_TIMEOUT`` to form its process group.
    TorchRL 0.14.1 allows 60 s (``torchrl.weight_update._ray._DIST_TIMEOUT``, no option), and
    they include starting a Ray worker process for the actor that hands the actors the
    learner's address: on a loaded machine (the test suite beside it) that can take longer,
    and the run then ended with a ``DistStoreError``. The learner's side is the one that waits."""
    from torchrl.weight_update import _ray

    _ray._DIST_TIMEOUT = max(_ray._DIST_TIMEOUT, WEIGHT_SYNC_TIMEOUT)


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
    patient_weight_sync()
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


def ray_worker_envs(cfg: Any, num_envs: int, workers: int) -> list[Callable[[], Any]]:
    """Constructors of ``workers`` batches of ``num_envs / workers`` training envs, seeded
    apart from each other (``env_seed``)."""
    return [
        functools.partial(make_run_env, cfg, "worker", num_envs // workers, rank=rank)
        for rank in range(workers)
    ]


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
