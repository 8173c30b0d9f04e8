"""The optimizers the actor-critic recipes share, and hogwild's optimizer state in shared
memory."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

_MOMENTS = {"rmsprop": ("square_avg",), "adam": ("exp_avg", "exp_avg_sq")}
"""The per-parameter state tensors torch's RMSprop and Adam keep besides ``step``."""


class SharedOptimizerState:
    """RMSprop's or Adam's statistics and step count for ``params``, in shared memory: every
    process whose optimizer is built with ``make_optimizer(..., shared=this)`` on the same
    (shared) parameters updates the same statistics, as hogwild's workers do. A ``Stateful``
    for checkpoints."""

    def __init__(self, params: Iterable[nn.Parameter], kind: str) -> None:
        if kind not in _MOMENTS:
            raise ValueError(f"optimizer must be rmsprop or adam, got {kind!r}")
        self.tensors: list[dict[str, torch.Tensor]] = []
        for param in params:
            state = {"step": torch.zeros(())}
            state.update({name: torch.zeros_like(param.data) for name in _MOMENTS[kind]})
            self.tensors.append({key: value.share_memory_() for key, value in state.items()})

    def state_dict(self) -> list[dict[str, torch.Tensor]]:
        return [{k: v.clone() for k, v in s.items()} for s in self.tensors]

    def load_state_dict(self, state: list[dict[str, torch.Tensor]]) -> None:
        for target, saved in zip(self.tensors, state, strict=True):
            for key, value in saved.items():
                target[key].copy_(value)


def make_optimizer(
    params: Iterable[torch.nn.Parameter],
    kind: str,
    *,
    lr: float,
    eps: float | None = None,
    shared: SharedOptimizerState | None = None,
    fused: bool = False,
) -> torch.optim.Optimizer:
    """RMSProp with A3C's smoothing (alpha 0.99), or Adam; both with ``eps`` added to the root
    mean square they divide by (default: 1e-5 for RMSProp, A3C's; 1e-8 for Adam, torch's).
    Both are torch's multi-tensor implementation (``foreach=True``), the same values as its
    per-parameter loop to the bit and faster on small networks, where the CPU default is the
    loop. ``fused`` (Adam on its own
    state): torch's fused kernel, faster still, equal to float32's rounding only (so a seed's
    run goes elsewhere); PPO, whose defaults were counted with it, takes it. With ``shared``,
    the optimizer's state is those tensors, which it updates in place, so hogwild workers step
    one state in shared memory (``tests/test_optim.py``)."""
    params = list(params)
    if eps is None:
        eps = 1e-5 if kind == "rmsprop" else 1e-8
    optimizer: torch.optim.Optimizer
    if kind == "rmsprop":
        optimizer = torch.optim.RMSprop(params, lr=lr, alpha=0.99, eps=eps, foreach=True)
    elif kind == "adam" and fused:
        if shared is not None:
            raise ValueError("fused Adam keeps its own state; shared state takes foreach")
        optimizer = torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    elif kind == "adam":
        optimizer = torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)
    else:
        raise ValueError(f"optimizer must be rmsprop or adam, got {kind!r}")
    if shared is not None:
        for param, state in zip(params, shared.tensors, strict=True):
            optimizer.state[param] = state
    return optimizer


def clip_grad_norm(parameters: Iterable[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_(parameters, max_norm)``: the gradients scaled by
    ``min(1, max_norm / (norm + 1e-6))`` in place, the norm (before clipping) returned. Where
    every gradient is on one device with one dtype, the same four foreach operations that
    torch runs, without its per-call grouping and checks (the same values to the bit,
    ``tests/test_optim.py``; the cost in ``benchmarks/update.py``); otherwise torch's own."""
    parameters = list(parameters)
    grads = [p.grad for p in parameters if p.grad is not None]
    kinds = {(g.device, g.dtype, g.layout) for g in grads}
    if len(grads) != len(parameters) or len(kinds) != 1 or grads[0].layout != torch.strided:
        return nn.utils.clip_grad_norm_(parameters, max_norm)
    with torch.no_grad():
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
        torch._foreach_mul_(grads, torch.clamp(float(max_norm) / (norm + 1e-6), max=1.0))
    return norm


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Every parameter group's learning rate to ``lr``."""
    for group in optimizer.param_groups:
        group["lr"] = lr
