"""Exact dynamic-programming solvers for a known tabular model ``(P, R, terminal)``.

The model: ``P[s, a, s']`` transition probabilities (``[S, A, S]``), ``R[s, a]`` expected reward
(``[S, A]``) and ``terminal[s]`` (``[S]`` bool). A terminal state's action ends the episode after
its reward, so nothing is bootstrapped from it, whatever its row of ``P`` holds:

    Q(s, a) = R(s, a) + gamma * (1 - terminal(s)) * sum_s' P(s, a, s') V(s')

Everything is computed in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class TabularSolution:
    """V (``[S]``), Q (``[S, A]``), the greedy policy (``[S]`` action indices) and sweeps used."""

    V: torch.Tensor
    Q: torch.Tensor
    policy: torch.Tensor
    iterations: int


def _check_model(
    P: torch.Tensor, R: torch.Tensor, terminal: torch.Tensor, gamma: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if P.dim() != 3 or P.shape[0] != P.shape[2]:
        raise ValueError(f"P must have shape [S, A, S], got {list(P.shape)}")
    n_states, n_actions = P.shape[:2]
    if R.shape != (n_states, n_actions):
        raise ValueError(f"R must have shape [{n_states}, {n_actions}], got {list(R.shape)}")
    if terminal.shape != (n_states,):
        raise ValueError(f"terminal must have shape [{n_states}], got {list(terminal.shape)}")
    P, R, terminal = P.double(), R.double(), terminal.bool()
    row_sums = P[~terminal].sum(-1)
    if row_sums.numel() and not torch.allclose(row_sums, torch.ones_like(row_sums), atol=1e-9):
        worst = int((row_sums - 1).abs().max(-1).values.argmax())
        state = int(torch.nonzero(~terminal)[worst])
        raise ValueError(
            f"rows of P for non-terminal states must sum to 1; state {state}'s do not: "
            f"{row_sums[worst].tolist()}"
        )
    return P, R, terminal


def q_from_v(
    P: torch.Tensor, R: torch.Tensor, terminal: torch.Tensor, V: torch.Tensor, *, gamma: float
) -> torch.Tensor:
    """One Bellman backup: ``Q(s,a) = R(s,a) + gamma (1 - terminal(s)) sum_s' P(s,a,s') V(s')``."""
    bootstrap = torch.einsum("sat,t->sa", P.double(), V.double())
    return R.double() + gamma * (~terminal.bool()).double().unsqueeze(-1) * bootstrap


def bellman_optimality_residual(
    P: torch.Tensor, R: torch.Tensor, terminal: torch.Tensor, V: torch.Tensor, *, gamma: float
) -> float:
    """``max_s |max_a Q(s, a) - V(s)|`` with Q backed up from V: zero exactly at V*."""
    return float((q_from_v(P, R, terminal, V, gamma=gamma).max(-1).values - V).abs().max())


def value_iteration(
    P: torch.Tensor,
    R: torch.Tensor,
    terminal: torch.Tensor,
    *,
    gamma: float,
    tol: float = 1e-12,
    max_iterations: int = 100_000,
) -> TabularSolution:
    """Iterate ``V <- max_a [R + gamma P V]`` until successive sweeps differ by at most ``tol``.

    Raises RuntimeError when ``max_iterations`` sweeps do not converge (gamma = 1 with a state
    from which no policy reaches a terminal state, say).
    """
    P, R, terminal = _check_model(P, R, terminal, gamma)
    V = torch.zeros(P.shape[0], dtype=torch.float64)
    for iteration in range(1, max_iterations + 1):
        Q = q_from_v(P, R, terminal, V, gamma=gamma)
        V_new = Q.max(-1).values
        delta = float((V_new - V).abs().max())
        V = V_new
        if delta <= tol:
            Q = q_from_v(P, R, terminal, V, gamma=gamma)
            return TabularSolution(V=V, Q=Q, policy=greedy_policy(Q), iterations=iteration)
    raise RuntimeError(
        f"value iteration did not converge in {max_iterations} sweeps (last change {delta:.3g}); "
        f"with gamma = 1 every state needs a policy that reaches a terminal state"
    )


def _policy_matrix(policy: torch.Tensor, n_states: int, n_actions: int) -> torch.Tensor:
    if policy.shape == (n_states,):
        if policy.min() < 0 or policy.max() >= n_actions:
            raise ValueError(f"policy actions must be in 0..{n_actions - 1}")
        return torch.nn.functional.one_hot(policy.long(), n_actions).double()
    if policy.shape == (n_states, n_actions):
        pi = policy.double()
        if (pi < 0).any() or not torch.allclose(pi.sum(-1), torch.ones(n_states, dtype=pi.dtype)):
            raise ValueError("policy rows must be probability distributions over actions")
        return pi
    raise ValueError(
        f"policy must have shape [{n_states}] (actions) or [{n_states}, {n_actions}] "
        f"(probabilities), got {list(policy.shape)}"
    )


def policy_evaluation(
    P: torch.Tensor,
    R: torch.Tensor,
    terminal: torch.Tensor,
    policy: torch.Tensor,
    *,
    gamma: float,
) -> TabularSolution:
    """Exact V^pi by solving the linear system ``(I - gamma P_pi) V = R_pi``.

    ``policy`` is ``[S]`` action indices or ``[S, A]`` action probabilities. ``P_pi`` has zero rows
    on terminal states. Raises ValueError when the system is singular (gamma = 1 and the policy
    never reaches a terminal state from some state).
    """
    P, R, terminal = _check_model(P, R, terminal, gamma)
    n_states, n_actions = R.shape
    pi = _policy_matrix(policy, n_states, n_actions)
    P_pi = torch.einsum("sa,sat->st", pi, P) * (~terminal).double().unsqueeze(-1)
    R_pi = (pi * R).sum(-1)
    A = torch.eye(n_states, dtype=torch.float64) - gamma * P_pi
    try:
        V = torch.linalg.solve(A, R_pi)
    except RuntimeError as error:
        raise ValueError(
            "policy evaluation is singular: with gamma = 1 the policy must reach a terminal "
            "state from every state"
        ) from error
    Q = q_from_v(P, R, terminal, V, gamma=gamma)
    return TabularSolution(V=V, Q=Q, policy=greedy_policy(Q), iterations=1)


def policy_iteration(
    P: torch.Tensor,
    R: torch.Tensor,
    terminal: torch.Tensor,
    *,
    gamma: float,
    max_iterations: int = 1_000,
) -> TabularSolution:
    """Alternate exact evaluation and greedy improvement until the greedy policy is stable.

    Starts from the policy that is greedy in R alone. Ties keep the current action, so the loop
    ends even when several actions are optimal.
    """
    P, R, terminal = _check_model(P, R, terminal, gamma)
    policy = greedy_policy(R)
    for iteration in range(1, max_iterations + 1):
        solution = policy_evaluation(P, R, terminal, policy, gamma=gamma)
        Q = solution.Q
        current = Q.gather(-1, policy.unsqueeze(-1)).squeeze(-1)
        improves = Q.max(-1).values > current + 1e-12
        if not improves.any():
            return TabularSolution(V=solution.V, Q=Q, policy=policy, iterations=iteration)
        policy = torch.where(improves, Q.argmax(-1), policy)
    raise RuntimeError(f"policy iteration did not converge in {max_iterations} iterations")


def greedy_policy(Q: torch.Tensor) -> torch.Tensor:
    """``argmax_a Q(s, a)`` per state (``[S]`` int64); ties go to the lowest action index."""
    return Q.argmax(-1)


def pair_weights(keys: torch.Tensor) -> torch.Tensor:
    """``1 / count`` of each row's key among the batch's rows (``keys``: ``[B]`` or ``[B, k]``).

    As ``_weight`` of a ``half_mse`` loss on a table, it turns one SGD step on a batch into
    ``x(key) += alpha * (mean of the key's targets - x(key))`` for every key present: the
    tabular update applied once per key, however many envs hit it in the same step.
    """
    rows = keys.reshape(keys.shape[0], -1)
    _, inverse, counts = torch.unique(rows, dim=0, return_inverse=True, return_counts=True)
    return 1.0 / counts[inverse].double()


def optimal_actions(Q: torch.Tensor, *, atol: float = 1e-9) -> torch.Tensor:
    """``[S, A]`` bool: the actions whose value is within ``atol`` of the best in each state."""
    return Q.max(-1, keepdim=True).values - atol <= Q


def is_optimal(policy: torch.Tensor, Q_star: torch.Tensor, terminal: torch.Tensor) -> bool:
    """Whether the ``[S]`` greedy actions are optimal under ``Q_star`` in every non-terminal cell
    (in terminal cells every action exits alike)."""
    good = optimal_actions(Q_star).gather(-1, policy.long().unsqueeze(-1)).squeeze(-1)
    return bool(good[~terminal.bool()].all())


def q_table(qnet: torch.nn.Module) -> torch.Tensor:
    """The ``[S, A]`` table (float64) of a ``rlpipe.models.make_q_table`` network."""
    weight = next(qnet.parameters())
    return weight.detach().T.double().cpu()


def compare_q(Q: torch.Tensor, star: TabularSolution, terminal: torch.Tensor) -> dict[str, float]:
    """max |Q - Q*| over every cell and action, and whether Q's greedy policy is optimal."""
    return {
        "max_abs_q_error": float((Q - star.Q).abs().max()),
        "greedy_optimal": float(is_optimal(Q.argmax(-1), star.Q, terminal)),
    }
