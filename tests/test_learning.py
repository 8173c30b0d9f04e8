"""The learning tier: on a fixed seed and a short budget, each recipe's update must learn.

Each threshold lies far above what the same run reaches with its update broken (the learning
rate at 0, or the sign of the advantage or of the TD step flipped) and far below what it
reaches as it is, so that a refactor that breaks a gradient fails here, while a CPU whose
float32 rounding sends a seed elsewhere, or a busy machine under A3C's asynchronous workers,
does not. The runs behind each threshold are in docs/experiments.md (the learning tier).
``python -m pytest -k learns`` runs this tier alone.
"""

from __future__ import annotations

from typing import Any

from tests.conftest import load_recipe

QUIET = {"no_progress": True, "final_eval_episodes": 10, "log_every": 10_000, "seed": 1}

CASES: dict[str, tuple[str, dict[str, Any], str, float]] = {
    "a2c": (
        "a2c",
        {"env": "CartPole-v1", "total_frames": 20_000, "eval_every": 5000},
        "best_eval_return",
        150.0,
    ),
    "ppo": (
        "ppo",
        {
            "env": "CartPole-v1",
            "collector_backend": "process",
            "total_frames": 16_384,
            "eval_every": 4096,
        },
        "best_eval_return",
        150.0,
    ),
    "reinforce": (
        "reinforce",
        {"total_frames": 25_000, "eval_every": 5000},
        "best_eval_return",
        100.0,
    ),
    "dqn": (
        "dqn",
        {
            "env": "CartPole-v1",
            "total_frames": 3000,
            "eval_every": 1000,
            "learning_starts": 500,
            "hidden": (64, 64),
        },
        "best_eval_return",
        100.0,
    ),
    "a3c": (
        "a3c",
        {"total_frames": 120_000, "eval_every": 20_000, "workers": 2},
        "best_eval_return",
        450.0,
    ),
    "q_learning": ("q_learning", {"total_frames": 8000, "eval_every": 4000}, "greedy_optimal", 1.0),
    "sarsa": ("sarsa", {"total_frames": 16_000, "eval_every": 4000}, "greedy_optimal", 1.0),
}
"""Per test: the recipe, its options, the summary entry judged and the value it must reach."""


def learned(case: str, tmp_path: Any) -> tuple[float, dict[str, Any]]:
    name, options, metric, _ = CASES[case]
    recipe = load_recipe(name)
    cfg = recipe.Options(**{**QUIET, "log_dir": tmp_path / case, **options})
    summary = recipe.main(cfg)
    return float(summary[metric]), summary


def check(case: str, tmp_path: Any) -> None:
    value, summary = learned(case, tmp_path)
    assert value >= CASES[case][3], summary


def test_a2c_learns_cartpole_v1(tmp_path):
    check("a2c", tmp_path)


def test_ppo_learns_cartpole_v1(tmp_path):
    check("ppo", tmp_path)


def test_reinforce_learns_cartpole_v1(tmp_path):
    check("reinforce", tmp_path)


def test_dqn_learns_cartpole_v1(tmp_path):
    check("dqn", tmp_path)


def test_a3c_hogwild_learns_cartpole_balance(tmp_path):
    check("a3c", tmp_path)


def test_q_learning_learns_the_mazes_optimal_policy(tmp_path):
    check("q_learning", tmp_path)


def test_sarsa_learns_the_mazes_optimal_policy(tmp_path):
    check("sarsa", tmp_path)
