"""Drawing the maze: as text, as a matplotlib grid of values with greedy arrows, and as an RGB
frame (``MazeModel.render_text``, ``.plot`` and ``.frame`` call these)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


class MazeModel(Protocol):
    """What drawing reads of a maze (``envs.maze.MazeModel`` has it): its layout, its cells
    and their kinds, and the helpers that lay per-cell values out on the grid."""

    @property
    def rows(self) -> tuple[str, ...]: ...

    @property
    def cells(self) -> tuple[tuple[int, int], ...]: ...

    @property
    def kinds(self) -> tuple[str, ...]: ...

    @property
    def terminal(self) -> torch.Tensor: ...

    @property
    def height(self) -> int: ...

    @property
    def width(self) -> int: ...

    @property
    def num_states(self) -> int: ...

    def to_grid(self, values: torch.Tensor | list[Any]) -> list[list[Any]]: ...

    def greedy(self, policy: torch.Tensor) -> list[int]: ...

    def kind_grid(self) -> list[list[str]]: ...

    def plot(
        self, values: torch.Tensor, policy: torch.Tensor | None = None, **kwargs: Any
    ) -> Axes: ...


ARROWS: tuple[str, ...] = ("↑", "↓", "←", "→")
"""The arrow drawn for each action: up, down, left, right."""


def render_text(
    model: MazeModel,
    values: torch.Tensor | None = None,
    policy: torch.Tensor | None = None,
    agent: int | None = None,
) -> str:
    """The maze as text.

    With nothing given: the layout, with ``A`` at cell index ``agent`` if given. With ``values``
    (``[S]``): a table of numbers, walls blank. With ``policy`` (``[S]`` actions or ``[S, A]``
    probabilities): arrows on non-terminal cells, ``G``/``P`` on terminal ones.
    """
    if values is None and policy is None:
        grid = [list(row) for row in model.rows]
        if agent is not None:
            x, y = model.cells[agent]
            grid[model.height - y][x - 1] = "A"
        return "\n".join("".join(row) for row in grid)
    columns: list[list[str]] = [[] for _ in range(model.num_states)]
    if values is not None:
        for s, v in enumerate(values.tolist()):
            columns[s].append(f"{v:.3f}")
    if policy is not None:
        for s, a in enumerate(model.greedy(policy)):
            terminal_mark = "G" if model.kinds[s] == "goal" else "P"
            columns[s].append(terminal_mark if model.terminal[s] else ARROWS[a])
    labels = [" ".join(parts) for parts in columns]
    width = max(len(label) for label in labels)
    grid = model.to_grid([label.rjust(width) for label in labels])
    return "\n".join(
        "  ".join(" " * width if cell is None else cell for cell in row) for row in grid
    )


def plot(
    model: MazeModel,
    values: torch.Tensor,
    policy: torch.Tensor | None = None,
    *,
    ax: Axes | None = None,
    title: str | None = None,
    cmap: str = "RdYlGn",
) -> Axes:
    """Draw ``values`` (``[S]``) as a coloured grid, walls black, with greedy-policy arrows.

    Returns the matplotlib Axes (a new figure's when ``ax`` is None).
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(1.3 * model.width + 1, 1.3 * model.height))
    grid = np.array(
        [[np.nan if v is None else v for v in row] for row in model.to_grid(values)],
        dtype=float,
    )
    cmap_obj = plt.get_cmap(cmap).with_extremes(bad="black")
    image = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap_obj)
    ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    arrows = model.greedy(policy) if policy is not None else None
    for s, (x, y) in enumerate(model.cells):
        row, col = model.height - y, x - 1
        label = f"{float(values[s]):.2f}"
        if model.terminal[s]:
            label = f"{'G' if model.kinds[s] == 'goal' else 'P'}\n{label}"
        elif arrows is not None:
            label = f"{ARROWS[arrows[s]]}\n{label}"
        ax.text(col, row, label, ha="center", va="center", fontsize=11)
    ax.set_xticks(range(model.width), [str(x) for x in range(1, model.width + 1)])
    ax.set_yticks(range(model.height), [str(y) for y in range(model.height, 0, -1)])
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if title is not None:
        ax.set_title(title)
    return ax


def frame(
    model: MazeModel,
    *,
    agent: int | None = None,
    values: torch.Tensor | None = None,
    policy: torch.Tensor | None = None,
    path: list[int] | None = None,
    title: str | None = None,
    height: int = 240,
    width: int = 320,
) -> np.ndarray:
    """The maze as an RGB image ``[height, width, 3]`` (uint8): walls black, goal green, pit
    red; ``values`` and greedy ``policy`` arrows as ``plot`` draws them; the cells of
    ``path`` joined by a line; a blue disc on cell ``agent``."""
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width / 100, height / 100), dpi=100)
    ax = figure.add_subplot()
    if values is not None:
        model.plot(values, policy, ax=ax, title=title)
    else:
        kind_value = {"wall": np.nan, "goal": 1.0, "pit": -1.0}
        grid = np.array(
            [[kind_value.get(k, 0.0) for k in row] for row in model.kind_grid()], dtype=float
        )
        cmap = plt.get_cmap("RdYlGn").with_extremes(bad="black")
        ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, vmin=-1.5, vmax=1.5)
        ax.set_xticks([])
        ax.set_yticks([])
        if title is not None:
            ax.set_title(title)
    if path:
        cols = [x - 1 for x, _ in (model.cells[s] for s in path)]
        rows = [model.height - y for _, y in (model.cells[s] for s in path)]
        ax.plot(cols, rows, color="tab:blue", linewidth=2, alpha=0.6)
    if agent is not None:
        x, y = model.cells[agent]
        ax.scatter(
            [x - 1], [model.height - y], s=500, color="tab:blue", alpha=0.45, edgecolors="white"
        )
    figure.tight_layout()
    image = _figure_to_array(figure)
    return image[:height, :width]


def _figure_to_array(figure: Figure) -> np.ndarray:
    """A matplotlib figure rasterised to RGB ``[height, width, 3]`` (uint8)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba(), dtype=np.uint8)[..., :3].copy()
