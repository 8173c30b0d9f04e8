"""rlpipe: a TorchRL-based pipeline of the chapter's reinforcement-learning algorithms."""

from rlpipe.tabular import (
    TabularSolution,
    bellman_optimality_residual,
    greedy_policy,
    policy_evaluation,
    policy_iteration,
    q_from_v,
    value_iteration,
)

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
