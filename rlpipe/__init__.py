"""rlpipe: a TorchRL-based pipeline of the chapter's reinforcement-learning algorithms.

The tabular solvers are importable from here (``from rlpipe import value_iteration``); they are
loaded on first use, so that importing ``rlpipe.processes.forkserver`` does not import torch.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = [
    "TabularSolution",
    "__version__",
    "bellman_optimality_residual",
    "greedy_policy",
    "policy_evaluation",
    "policy_iteration",
    "q_from_v",
    "value_iteration",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from rlpipe import tabular

        return getattr(tabular, name)
    raise AttributeError(f"module 'rlpipe' has no attribute {name!r}")
