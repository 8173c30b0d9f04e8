"""The optimizers the actor-critic recipes share."""

from __future__ import annotations

from collections.abc import Iterable

import torch


def make_optimizer(
    params: Iterable[torch.nn.Parameter], kind: str, *, lr: float, eps: float = 1e-5
) -> torch.optim.Optimizer:
    """RMSProp with A3C's smoothing (alpha 0.99), or Adam; both with ``eps`` added to the root
    mean square they divide by. The for-loop implementation (``foreach=False``), so that
    hogwild workers can step one optimizer whose state lives in shared memory."""
    if kind == "rmsprop":
        return torch.optim.RMSprop(params, lr=lr, alpha=0.99, eps=eps, foreach=False)
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=False)
    raise ValueError(f"optimizer must be rmsprop or adam, got {kind!r}")
