"""Exact solvers: the chapter's worked numbers and hand-computed tiny models."""

import pytest
import torch

from envs.maze import ACTIONS, MazeModel
from rlpipe.tabular import (
    bellman_optimality_residual,
    policy_evaluation,
    policy_iteration,
    q_from_v,
    value_iteration,
)

RIGHT, LEFT, UP = ACTIONS.index("right"), ACTIONS.index("left"), ACTIONS.index("up")


@pytest.fixture(scope="module")
def chapter():
    model = MazeModel.from_layout()
    return model, value_iteration(model.P, model.R, model.terminal, gamma=0.9)


def test_chapter_numbers(chapter):
    model, sol = chapter
    assert sol.V[model.index(4, 3)].item() == pytest.approx(10.0, abs=1e-9)
    assert sol.V[model.index(3, 3)].item() == pytest.approx(8.0, abs=1e-9)
    assert sol.V[model.index(2, 1)].item() == pytest.approx(3.122, abs=1e-3)
    assert sol.Q[model.index(2, 1), RIGHT].item() == pytest.approx(3.122, abs=1e-3)
    assert sol.Q[model.index(2, 1), LEFT].item() == pytest.approx(0.629, abs=1e-3)
    assert torch.allclose(sol.V, sol.Q.max(-1).values, atol=0, rtol=0)


def test_chapter_pit_and_greedy_policy(chapter):
    model, sol = chapter
    assert sol.V[model.index(4, 2)].item() == pytest.approx(-10.0)
    assert sol.policy[model.index(1, 1)].item() == UP
    assert sol.policy[model.index(3, 3)].item() == RIGHT
    # (4,1): going up walks into the pit, so the optimum walks around it
    assert sol.policy[model.index(4, 1)].item() == LEFT


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_bellman_residual_and_policy_evaluation(slip):
    model = MazeModel.from_layout(slip=slip)
    sol = value_iteration(model.P, model.R, model.terminal, gamma=0.9)
    assert bellman_optimality_residual(model.P, model.R, model.terminal, sol.V, gamma=0.9) < 1e-8
    evaluated = policy_evaluation(model.P, model.R, model.terminal, sol.policy, gamma=0.9)
    assert torch.allclose(evaluated.V, sol.V, atol=1e-8)
    iterated = policy_iteration(model.P, model.R, model.terminal, gamma=0.9)
    assert torch.allclose(iterated.V, sol.V, atol=1e-8)
    # ties (e.g. up and right from (1,1) without slip) may be broken differently: both optimal
    chosen = sol.Q.gather(-1, iterated.policy.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(chosen, sol.V, atol=1e-8)


def test_residual_detects_a_wrong_value_function(chapter):
    model, sol = chapter
    wrong = sol.V.clone()
    wrong[model.index(2, 1)] += 0.5
    assert bellman_optimality_residual(model.P, model.R, model.terminal, wrong, gamma=0.9) > 0.4


def _chain():
    """Two states in a row, then a terminal one: s0 -> s1 -> s2 (exit +4).

    Action 0 moves right (reward 1), action 1 stays (reward 0). Terminal s2's exit pays 4.
    """
    P = torch.zeros(3, 2, 3, dtype=torch.float64)
    P[0, 0, 1] = P[1, 0, 2] = 1.0
    P[0, 1, 0] = P[1, 1, 1] = 1.0
    R = torch.tensor([[1.0, 0.0], [1.0, 0.0], [4.0, 4.0]], dtype=torch.float64)
    terminal = torch.tensor([False, False, True])
    return P, R, terminal


def test_hand_computed_chain_gamma_half():
    P, R, terminal = _chain()
    sol = value_iteration(P, R, terminal, gamma=0.5)
    # V(s2) = 4; V(s1) = 1 + 0.5 * 4 = 3; V(s0) = 1 + 0.5 * 3 = 2.5
    assert sol.V.tolist() == pytest.approx([2.5, 3.0, 4.0])
    # Q(s0, stay) = 0 + 0.5 * V(s0) = 1.25;  Q(s1, stay) = 0 + 0.5 * 3 = 1.5
    assert sol.Q[:, 1].tolist() == pytest.approx([1.25, 1.5, 4.0])
    assert sol.policy[:2].tolist() == [0, 0]


def test_policy_evaluation_by_hand_with_stochastic_policy():
    P, R, terminal = _chain()
    pi = torch.tensor([[0.5, 0.5], [1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    V = policy_evaluation(P, R, terminal, pi, gamma=0.5).V
    # V(s1) = 3; V(s0) = 0.5 (1 + 0.5 V(s1)) + 0.5 (0 + 0.5 V(s0))  =>  0.75 V(s0) = 1.25
    assert V.tolist() == pytest.approx([5 / 3, 3.0, 4.0])


def test_terminal_rows_of_p_are_ignored():
    P, R, terminal = _chain()
    P[2, :, 0] = 1.0  # a self-loop-style row on the terminal state must not be bootstrapped
    V = torch.tensor([2.5, 3.0, 4.0], dtype=torch.float64)
    assert q_from_v(P, R, terminal, V, gamma=0.5)[2].tolist() == [4.0, 4.0]


def test_gamma_one_with_an_improper_policy_is_reported():
    P, R, terminal = _chain()
    with pytest.raises(ValueError, match="singular"):
        policy_evaluation(P, R, terminal, torch.tensor([1, 1, 0]), gamma=1.0)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda P, R, t: (P, R, t, 1.5), "gamma must be in"),
        (lambda P, R, t: (P[:, :, :2], R, t, 0.5), "P must have shape"),
        (lambda P, R, t: (P, R[:, :1], t, 0.5), "R must have shape"),
        (lambda P, R, t: (P * 0.5, R, t, 0.5), r"state 0's do not"),
    ],
)
def test_bad_models_are_rejected(change, message):
    P, R, terminal, gamma = change(*_chain())
    with pytest.raises(ValueError, match=message):
        value_iteration(P, R, terminal, gamma=gamma)


def test_bad_policies_are_rejected():
    P, R, terminal = _chain()
    with pytest.raises(ValueError, match=r"actions must be in 0\.\.1"):
        policy_evaluation(P, R, terminal, torch.tensor([0, 2, 0]), gamma=0.5)
    with pytest.raises(ValueError, match="probability distributions"):
        policy_evaluation(P, R, terminal, torch.full((3, 2), 0.4), gamma=0.5)
