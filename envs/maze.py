"""The chapter's tabular grid maze, with its exact model.

A layout is text, top row first: ``#`` wall, ``.`` free cell, ``S`` start cell, ``G`` goal and
``P`` pit (both terminal). Cells are named by ``(x, y)`` counted from the bottom-left cell
``(1, 1)`` and indexed ``0 .. S-1`` in reading order (top row first, left to right), walls skipped.

Reward semantics (the classic gridworld's): every action taken in a non-terminal cell yields
``step_reward``; in a terminal cell every action exits, yielding that cell's reward and ending the
episode. So the exact model has ``R[s, a] = goal_reward`` (or ``pit_reward``) on terminal cells and
all-zero rows ``P[s, a, :]`` there: after the exit there is no next state.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from envs import maze_drawing
from envs._batched import (
    TensorStepEnv,
    check_max_steps,
    done_spec,
    reward_spec,
    step_flags,
)
from envs.maze_drawing import ARROWS as ARROWS

if TYPE_CHECKING:
    from matplotlib.axes import Axes

DEFAULT_LAYOUT = "...G\n.#.P\n...."
"""The chapter's 3x4 maze: wall at (2,2), pit at (4,2), goal at (4,3)."""

ACTIONS: tuple[str, ...] = ("up", "down", "left", "right")
_DELTAS: tuple[tuple[int, int], ...] = ((0, 1), (0, -1), (-1, 0), (1, 0))
_PERPENDICULAR: tuple[tuple[int, int], ...] = ((2, 3), (2, 3), (0, 1), (0, 1))
_CELL_KINDS = {"#": "wall", ".": "free", "S": "start", "G": "goal", "P": "pit"}
_START_CHOICES = ("layout", "uniform", "nonterminal")


def _read_layout(layout: str | Path | None) -> str:
    if layout is None:
        return DEFAULT_LAYOUT
    if isinstance(layout, Path):
        if not layout.is_file():
            raise ValueError(f"layout file {str(layout)!r} does not exist")
        return layout.read_text()
    if "\n" not in layout and Path(layout).is_file():
        return Path(layout).read_text()
    if "\n" not in layout and set(layout.strip()) - set(_CELL_KINDS):
        raise ValueError(
            f"layout {layout!r} is neither an existing file nor a one-row layout "
            f"(allowed characters: {', '.join(f'{c!r} {k}' for c, k in _CELL_KINDS.items())})"
        )
    return layout


def parse_layout(text: str) -> list[str]:
    """Split layout text into rows (top first), checking every character and row length.

    Whitespace around each row and blank lines around the layout are ignored. Errors name the
    row and column counted from 1, top-left first.
    """
    rows = [line.strip() for line in text.strip().splitlines()]
    if not rows or not rows[0]:
        raise ValueError("layout is empty: give at least one row of '#', '.', 'S', 'G', 'P'")
    width = len(rows[0])
    for r, row in enumerate(rows, start=1):
        for c, char in enumerate(row, start=1):
            if char not in _CELL_KINDS:
                allowed = ", ".join(f"{k!r} {v}" for k, v in _CELL_KINDS.items())
                raise ValueError(
                    f"layout row {r}, column {c}: unknown character {char!r}; allowed: {allowed}"
                )
        if len(row) != width:
            raise ValueError(
                f"layout row {r} has {len(row)} columns but row 1 has {width}: rows must be "
                f"equally long (ragged row {r}, column {min(len(row), width) + 1})"
            )
    if not any(ch in ".S" for row in rows for ch in row):
        raise ValueError("layout has no free cell ('.' or 'S') in any row or column")
    if not any(ch in "GP" for row in rows for ch in row):
        raise ValueError("layout has no terminal cell ('G' goal or 'P' pit) in any row or column")
    return rows


@dataclass(frozen=True)
class MazeModel:
    """A parsed maze and its exact model.

    Attributes:
        rows: the layout, top row first.
        cells: ``cells[s]`` is the ``(x, y)`` of cell index ``s``, (1, 1) bottom-left.
        kinds: ``kinds[s]`` is ``"free"``, ``"start"``, ``"goal"`` or ``"pit"``.
        P: ``[S, A, S]`` float64, ``P[s, a, s']`` the probability of moving to ``s'``; zero rows
            on terminal cells (the episode ends).
        R: ``[S, A]`` float64 expected reward of taking ``a`` in ``s``.
        terminal: ``[S]`` bool, goal and pit cells.
        next_cell: ``[S, A]`` int64, where moving in direction ``a`` (without slip) leads.
        slip: probability of moving in one of the two perpendicular directions instead.
    """

    rows: tuple[str, ...]
    cells: tuple[tuple[int, int], ...]
    kinds: tuple[str, ...]
    P: torch.Tensor
    R: torch.Tensor
    terminal: torch.Tensor
    next_cell: torch.Tensor
    slip: float
    step_reward: float
    goal_reward: float
    pit_reward: float

    @classmethod
    def from_layout(
        cls,
        layout: str | Path | None = None,
        *,
        slip: float = 0.0,
        step_reward: float = -1.0,
        goal_reward: float = 10.0,
        pit_reward: float = -10.0,
    ) -> MazeModel:
        """Parse ``layout`` (text, a file path, or None for the chapter's maze) and build P, R."""
        if not 0.0 <= slip <= 1.0:
            raise ValueError(f"slip must be a probability in [0, 1], got {slip}")
        rows = parse_layout(_read_layout(layout))
        height = len(rows)
        cells: list[tuple[int, int]] = []
        kinds: list[str] = []
        for r, row in enumerate(rows):
            for c, char in enumerate(row):
                if char != "#":
                    cells.append((c + 1, height - r))
                    kinds.append(_CELL_KINDS[char])
        index = {xy: s for s, xy in enumerate(cells)}
        n_states, n_actions = len(cells), len(ACTIONS)

        next_cell = torch.empty(n_states, n_actions, dtype=torch.int64)
        for s, (x, y) in enumerate(cells):
            for a, (dx, dy) in enumerate(_DELTAS):
                next_cell[s, a] = index.get((x + dx, y + dy), s)

        terminal = torch.tensor([k in ("goal", "pit") for k in kinds])
        P = torch.zeros(n_states, n_actions, n_states, dtype=torch.float64)
        R = torch.full((n_states, n_actions), step_reward, dtype=torch.float64)
        for s, kind in enumerate(kinds):
            if kind == "goal":
                R[s] = goal_reward
            elif kind == "pit":
                R[s] = pit_reward
            else:
                for a in range(n_actions):
                    side1, side2 = _PERPENDICULAR[a]
                    P[s, a, next_cell[s, a]] += 1.0 - slip
                    P[s, a, next_cell[s, side1]] += slip / 2
                    P[s, a, next_cell[s, side2]] += slip / 2
        return cls(
            rows=tuple(rows),
            cells=tuple(cells),
            kinds=tuple(kinds),
            P=P,
            R=R,
            terminal=terminal,
            next_cell=next_cell,
            slip=slip,
            step_reward=step_reward,
            goal_reward=goal_reward,
            pit_reward=pit_reward,
        )

    @property
    def num_states(self) -> int:
        return len(self.cells)

    @property
    def num_actions(self) -> int:
        return len(ACTIONS)

    @property
    def width(self) -> int:
        return len(self.rows[0])

    @property
    def height(self) -> int:
        return len(self.rows)

    def index(self, x: int, y: int) -> int:
        """Cell index of ``(x, y)``; a ValueError for walls and cells outside the grid."""
        try:
            return self.cells.index((x, y))
        except ValueError:
            raise ValueError(
                f"({x}, {y}) is not a cell of this maze: x must be in 1..{self.width}, "
                f"y in 1..{self.height}, and the cell must not be a wall"
            ) from None

    def coords(self, s: int) -> tuple[int, int]:
        """``(x, y)`` of cell index ``s``."""
        return self.cells[s]

    def start_cells(self, start: str | tuple[int, int] | None = None) -> list[int]:
        """Cell indices an episode may start from.

        ``None`` picks the layout's ``S`` cells if it has any, else every non-wall cell (the
        chapter lets the agent start anywhere). ``"layout"``: the ``S`` cells; ``"uniform"``:
        every non-wall cell; ``"nonterminal"``: every non-wall, non-terminal cell; ``(x, y)``:
        that one cell.
        """
        if isinstance(start, tuple):
            return [self.index(*start)]
        has_s = "start" in self.kinds
        if start is None:
            start = "layout" if has_s else "uniform"
        if start == "layout":
            if not has_s:
                raise ValueError("start='layout' but the layout has no 'S' cell")
            return [s for s, k in enumerate(self.kinds) if k == "start"]
        if start == "uniform":
            return list(range(self.num_states))
        if start == "nonterminal":
            return [s for s in range(self.num_states) if not self.terminal[s]]
        raise ValueError(
            f"start must be None, one of {_START_CHOICES} or an (x, y) tuple, got {start!r}"
        )

    def to_grid(self, values: torch.Tensor | list[Any]) -> list[list[Any]]:
        """Lay a per-cell sequence out as rows, top row first, with None for walls."""
        flat = values.tolist() if isinstance(values, torch.Tensor) else list(values)
        if len(flat) != self.num_states:
            raise ValueError(f"expected {self.num_states} per-cell values, got {len(flat)}")
        grid: list[list[Any]] = [[None] * self.width for _ in range(self.height)]
        for s, (x, y) in enumerate(self.cells):
            grid[self.height - y][x - 1] = flat[s]
        return grid

    def greedy(self, policy: torch.Tensor) -> list[int]:
        """The greedy actions of ``[S]`` actions or ``[S, A]`` values or probabilities."""
        if policy.dim() == 2:
            policy = policy.argmax(-1)
        return [int(a) for a in policy.tolist()]

    def render_text(
        self,
        values: torch.Tensor | None = None,
        policy: torch.Tensor | None = None,
        agent: int | None = None,
    ) -> str:
        """The maze as text: the layout (``A`` on cell ``agent``), a table of ``values`` or the
        greedy ``policy``'s arrows (``envs.maze_drawing.render_text``)."""
        return maze_drawing.render_text(self, values, policy, agent)

    def plot(self, values: torch.Tensor, policy: torch.Tensor | None = None, **kwargs: Any) -> Axes:
        """``values`` as a coloured grid with greedy-policy arrows (``envs.maze_drawing.plot``)."""
        return maze_drawing.plot(self, values, policy, **kwargs)

    def greedy_path(self, policy: torch.Tensor, start: int, *, max_steps: int = 100) -> list[int]:
        """The cells a greedy agent visits from cell ``start`` without slipping, ``start``
        first, up to the terminal cell it reaches (or ``max_steps`` moves, if it loops).
        ``policy``: ``[S]`` actions or ``[S, A]`` action values or probabilities."""
        if not 0 <= start < self.num_states:
            raise ValueError(f"start must be a cell index in 0..{self.num_states - 1}, got {start}")
        actions = self.greedy(policy)
        path = [start]
        while not self.terminal[path[-1]] and len(path) <= max_steps:
            path.append(int(self.next_cell[path[-1], actions[path[-1]]]))
        return path

    def frame(self, **kwargs: Any) -> np.ndarray:
        """The maze as an RGB image (``envs.maze_drawing.frame``)."""
        return maze_drawing.frame(self, **kwargs)

    def kind_grid(self) -> list[list[str]]:
        grid: list[list[str]] = [["wall"] * self.width for _ in range(self.height)]
        for (x, y), kind in zip(self.cells, self.kinds, strict=True):
            grid[self.height - y][x - 1] = kind
        return grid


class MazeDynamics:
    """One step of the maze for a batch of cells, given one uniform draw ``u`` in [0, 1) per
    cell: the exit action of a goal or pit cell ends the episode where it is; any other action
    moves in its direction, or, with probability ``slip``, in one of the two perpendicular ones
    (split equally); walls and edges leave the cell in place. Its transition probabilities are
    ``MazeModel.P`` (``tests/test_maze.py``); ``MazeEnv`` and ``MazeGymEnv`` both step with it."""

    def __init__(self, model: MazeModel, device: torch.device | str = "cpu") -> None:
        self.next_cell = model.next_cell.to(device)
        self.perpendicular = torch.tensor(_PERPENDICULAR, device=device)
        self.reward = model.R.to(device=device, dtype=torch.float32)
        self.terminal = model.terminal.to(device)
        self.slip = model.slip

    def step(
        self, cell: torch.Tensor, action: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(next_cell, reward, terminated)`` for int64 ``cell`` and ``action``, all ``[n]``."""
        exits = self.terminal[cell]
        side = self.perpendicular[action]
        direction = torch.where(
            u < self.slip / 2, side[:, 0], torch.where(u < self.slip, side[:, 1], action)
        )
        moved = self.next_cell[cell, direction]
        return torch.where(exits, cell, moved), self.reward[cell, action], exits


class MazeEnv(TensorStepEnv):
    """The grid maze as a batched TorchRL environment (batch size ``[num_envs]``).

    Keys: ``action`` (int64 in 0..3: up, down, left, right), ``cell`` (int64 cell index),
    ``observation`` (float32 one-hot of ``cell``, ``[S]``), ``step_count`` (int64, ``[1]``),
    ``episode_reward`` (float32, ``[1]``), ``("next", "reward")`` (float32, ``[1]``),
    ``done``/``terminated``/``truncated``. The episode terminates on the exit action of a goal
    or pit cell and is truncated after ``max_steps`` steps (None: never). The counters are
    those TorchRL's ``StepCounter`` and ``RewardSum`` write, to the bit (``tests/test_maze.py``),
    kept here so that the maze steps on arrays (``TensorStepEnv``) with no transform.

    Args:
        layout: layout text, a path to a layout file, or None for the chapter's 3x4 maze.
        num_envs: number of independent mazes stepped together.
        slip: probability of moving in one of the two perpendicular directions instead (split
            equally); 0 makes the maze deterministic.
        step_reward: reward of every action taken in a non-terminal cell.
        goal_reward: reward of the exit action in a goal cell.
        pit_reward: reward of the exit action in a pit cell.
        start: where episodes start; see ``MazeModel.start_cells``.
        max_steps: steps after which an episode is truncated (None: never).
        device: where the env's tensors are put (it steps on the CPU).
    """

    def __init__(
        self,
        *,
        layout: str | Path | None = None,
        num_envs: int = 1,
        slip: float = 0.0,
        step_reward: float = -1.0,
        goal_reward: float = 10.0,
        pit_reward: float = -10.0,
        start: str | tuple[int, int] | None = None,
        max_steps: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        check_max_steps(max_steps)
        self.model = MazeModel.from_layout(
            layout,
            slip=slip,
            step_reward=step_reward,
            goal_reward=goal_reward,
            pit_reward=pit_reward,
        )
        self.max_steps = max_steps
        n_states = self.model.num_states
        self._start_cells = torch.tensor(self.model.start_cells(start))
        self._dynamics = MazeDynamics(self.model)
        self._cell = np.zeros(num_envs, dtype=np.int64)
        self._steps = np.zeros((num_envs, 1), dtype=np.int64)
        self._returns = np.zeros((num_envs, 1), dtype=np.float32)
        self._rng = torch.Generator()
        self._rng.manual_seed(int(torch.randint(0, 2**62, ()).item()))

        shape = (num_envs,)
        dev = self.device
        steps_bound = torch.iinfo(torch.int64).max if max_steps is None else max_steps
        self.full_observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(*shape, n_states), dtype=torch.float32),
            cell=Categorical(n_states, shape=shape, dtype=torch.int64),
            step_count=Bounded(0, steps_bound, shape=(*shape, 1), dtype=torch.int64),
            episode_reward=Unbounded(shape=(*shape, 1), dtype=torch.float32),
            shape=shape,
            device=dev,
        )
        self.full_action_spec = Composite(
            action=Categorical(len(ACTIONS), shape=shape, dtype=torch.int64),
            shape=shape,
            device=dev,
        )
        self.full_reward_spec = reward_spec(num_envs, dev)
        self.full_done_spec = done_spec(num_envs, dev)

    def _entries(self) -> dict[str, np.ndarray]:
        one_hot = np.zeros((len(self._cell), self.model.num_states), dtype=np.float32)
        one_hot[np.arange(len(self._cell)), self._cell] = 1.0
        return {
            "cell": self._cell.copy(),
            "observation": one_hot,
            "step_count": self._steps.copy(),
            "episode_reward": self._returns.copy(),
        }

    def reset_numpy(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        # A start drawn for every env, whichever are reset: as the maze always has drawn them.
        pick = torch.randint(len(self._start_cells), self.batch_size, generator=self._rng)
        self._cell[ids] = self._start_cells[pick].numpy()[ids]
        self._steps[ids] = 0
        self._returns[ids] = 0.0
        return self._entries()

    def step_numpy(self, action: np.ndarray) -> dict[str, np.ndarray]:
        u = torch.rand(self.batch_size, generator=self._rng)
        actions = torch.from_numpy(np.asarray(action, dtype=np.int64).reshape(-1))
        cell, reward, exits = self._dynamics.step(torch.from_numpy(self._cell), actions, u)
        self._cell, rewards = cell.numpy(), reward.numpy()[:, None]
        self._steps += 1
        self._returns += rewards
        terminated = exits.numpy()
        if self.max_steps is None:
            truncated = np.zeros_like(terminated)
        else:
            truncated = self._steps[:, 0] >= self.max_steps
        return {
            **self._entries(),
            "reward": rewards.copy(),
            **step_flags(terminated, truncated),
        }

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._rng.manual_seed(seed)

    def cell(self, index: int = 0) -> int:
        """The cell index where environment ``index`` of the batch stands."""
        return int(self._cell[index])

    def render_text(self, index: int = 0) -> str:
        """The layout with ``A`` where environment ``index`` of the batch stands."""
        return self.model.render_text(agent=self.cell(index))
