"""Where collection runs, chosen by ``--collector-backend``: in this process (``local_collector``:
a ``RolloutCollector`` where the env steps on plain tensors, else TorchRL's ``Collector``), in a
``PipelinedCollector``'s worker process, in worker processes that deliver batches first-ready,
first-served (``async_workers``: TorchRL's ``MultiAsyncCollector``), or in Ray actors
(``rlpipe.collectors.ray``). Every one has TorchRL's interface: iterate it,
``update_policy_weights_()``, ``shutdown()``.

Each name is imported from its module on first use, so a run that collects in its own process
imports neither TorchRL's multiprocess collectors nor Ray's."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from rlpipe.config import (
    CollectorBackendOptions,
    CollectorOptions,
    RayWorkersOption,
    check_backend,
)

if TYPE_CHECKING:
    from rlpipe.collectors.factory import (
        ON_CPU,
        async_collector,
        async_workers,
        env_batches,
        make_collector,
    )
    from rlpipe.collectors.pipelined import PipelinedCollector
    from rlpipe.collectors.rollout import (
        RolloutCollector,
        finished_returns,
        local_collector,
        tensor_env,
    )

_LAZY = {
    "ON_CPU": "rlpipe.collectors.factory",
    "async_collector": "rlpipe.collectors.factory",
    "async_workers": "rlpipe.collectors.factory",
    "env_batches": "rlpipe.collectors.factory",
    "make_collector": "rlpipe.collectors.factory",
    "PipelinedCollector": "rlpipe.collectors.pipelined",
    "RolloutCollector": "rlpipe.collectors.rollout",
    "finished_returns": "rlpipe.collectors.rollout",
    "local_collector": "rlpipe.collectors.rollout",
    "tensor_env": "rlpipe.collectors.rollout",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rlpipe.collectors' has no attribute {name!r}")


__all__ = [
    "ON_CPU",
    "CollectorBackendOptions",
    "CollectorOptions",
    "PipelinedCollector",
    "RayWorkersOption",
    "RolloutCollector",
    "async_collector",
    "async_workers",
    "check_backend",
    "env_batches",
    "finished_returns",
    "local_collector",
    "make_collector",
    "tensor_env",
]
