"""Value iteration (or policy iteration) on the grid maze's exact model.

Value iteration repeats the Bellman optimality backup until V stops changing:

    V(s) <- max_a [ R(s, a) + gamma * sum_s' P(s, a, s') V(s') ]

(Bellman 1957; Sutton & Barto, ch. 4.4). Terminal cells exit with their reward and bootstrap
nothing. Prints V* as a grid (top row first, walls blank) and the greedy policy as arrows. It
learns from the model, not from samples, so it has no collector and no trainer loop.

    python recipes/value_iteration.py
    python recipes/value_iteration.py --gamma 0.99 --slip 0.2 --json
    python recipes/value_iteration.py --layout my_maze.txt --method policy-iteration
    python recipes/value_iteration.py --path-gif path.gif --path-start 1 1
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from rlpipe.harness import parse, run
from rlpipe.options import POSITIVE, UNIT, Checked, OptionError, Range


@dataclass
class Options(Checked):
    layout: Path | None = None
    """Layout file, rows top first: '#' wall, '.' free, 'S' start, 'G' goal, 'P' pit.
    Default: the chapter's 3x4 maze."""
    gamma: Annotated[float, UNIT] = 0.9
    """Discount factor in [0, 1]."""
    slip: Annotated[float, UNIT] = 0.0
    """Probability of moving to one of the two perpendicular cells instead, in [0, 1]."""
    step_reward: Annotated[float, Range()] = -1.0
    """Reward of every action in a non-terminal cell."""
    goal_reward: Annotated[float, Range()] = 10.0
    """Reward of exiting a goal cell."""
    pit_reward: Annotated[float, Range()] = -10.0
    """Reward of exiting a pit cell."""
    method: Literal["value-iteration", "policy-iteration"] = "value-iteration"
    """Which exact solver to run (both give V*)."""
    tol: Annotated[float, POSITIVE] = 1e-12
    """Value iteration stops when no value changes by more than this (> 0)."""
    json: bool = False
    """Print {"V", "Q", "policy"} as JSON instead of text grids."""
    path_gif: Path | None = None
    """Also write the greedy agent's path as an animated GIF here: one frame per move from
    --path-start over V* and the greedy arrows."""
    path_start: tuple[int, int] = (1, 1)
    """The (x, y) cell the --path-gif agent starts from (bottom-left is (1, 1))."""


if __name__ == "__main__":
    cfg = parse(Options, doc=__doc__)  # --help and a bad option answer before torch

from envs.maze import ACTIONS, ARROWS, MazeModel
from rlpipe.tabular import bellman_optimality_residual, policy_iteration, value_iteration
from rlpipe.video import write_video


def main(cfg: Options) -> dict[str, Any]:
    """Solve the maze; return V and Q as grids (rows top first, None for walls) and the policy."""
    cfg.check()
    if cfg.path_gif is not None and cfg.path_gif.suffix.lower() != ".gif":
        raise OptionError(f"--path-gif must end in .gif, got {str(cfg.path_gif)!r}")
    if cfg.layout is not None and not cfg.layout.is_file():
        raise OptionError(f"--layout {str(cfg.layout)!r}: no such file")
    try:
        model = MazeModel.from_layout(
            cfg.layout,
            slip=cfg.slip,
            step_reward=cfg.step_reward,
            goal_reward=cfg.goal_reward,
            pit_reward=cfg.pit_reward,
        )
    except ValueError as error:
        raise OptionError(f"--layout {cfg.layout}: {error}") from None

    if cfg.method == "value-iteration":
        solution = value_iteration(model.P, model.R, model.terminal, gamma=cfg.gamma, tol=cfg.tol)
    else:
        solution = policy_iteration(model.P, model.R, model.terminal, gamma=cfg.gamma)
    residual = bellman_optimality_residual(
        model.P, model.R, model.terminal, solution.V, gamma=cfg.gamma
    )
    policy_names = [
        None if model.terminal[s] else ACTIONS[int(a)] for s, a in enumerate(solution.policy)
    ]
    result = {
        "V": model.to_grid(solution.V),
        "Q": {name: model.to_grid(solution.Q[:, a]) for a, name in enumerate(ACTIONS)},
        "policy": model.to_grid(policy_names),
        "method": cfg.method,
        "iterations": solution.iterations,
        "bellman_residual": residual,
    }
    if cfg.path_gif is not None:
        try:
            start = model.index(*cfg.path_start)
        except ValueError as error:
            raise OptionError(f"--path-start {cfg.path_start}: {error}") from None
        path = model.greedy_path(solution.policy, start)
        frames = [
            model.frame(agent=cell, values=solution.V, policy=solution.policy, path=path[: i + 1])
            for i, cell in enumerate(path)
        ]
        write_video(frames, cfg.path_gif, fps=2)
        result["path"] = [model.coords(cell) for cell in path]
    if cfg.json:
        print(json.dumps(result))
    else:
        print(
            f"V* ({cfg.method}, gamma={cfg.gamma}, slip={cfg.slip}, "
            f"{solution.iterations} iterations, Bellman residual {residual:.1e}):"
        )
        print(model.render_text(values=solution.V))
        legend = " ".join(f"{arrow} {name}" for arrow, name in zip(ARROWS, ACTIONS, strict=True))
        print(f"\ngreedy policy ({legend}):")
        print(model.render_text(policy=solution.policy))
    return result


if __name__ == "__main__":
    run(main, cfg)
