"""The grid maze as a Gymnasium environment, registered as ``rlpipe/Maze-v0``.

Other libraries can train on it with ``gymnasium.make("rlpipe/Maze-v0", slip=0.2)`` after
``import envs``. It steps with ``envs.maze.MazeDynamics``, as ``envs.maze.MazeEnv`` does, on one
uniform draw of Gymnasium's ``np_random`` per step.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch

from envs.maze import MazeDynamics, MazeModel
from envs.registry import ENVS


class MazeGymEnv(gym.Env[Any, Any]):
    """Observation: the cell index, ``Discrete(S)``; action: ``Discrete(4)``, up/down/left/right.

    Keyword arguments are those of ``envs.maze.MazeEnv`` but ``num_envs`` and ``device``
    (``layout``, ``slip``, the rewards, ``start``); ``render_mode="ansi"`` renders text.
    Truncation comes from Gymnasium's ``max_episode_steps``.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": int(ENVS["maze"].control_hz)}  # noqa: RUF012

    def __init__(
        self,
        *,
        start: str | tuple[int, int] | None = None,
        render_mode: str | None = None,
        **maze: Any,
    ) -> None:
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.model = MazeModel.from_layout(maze.pop("layout", None), **maze)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Discrete(self.model.num_states)
        self.action_space = gym.spaces.Discrete(self.model.num_actions)
        self._starts = self.model.start_cells(start)
        self._dynamics = MazeDynamics(self.model)
        self._cell = self._starts[0]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        self._cell = int(self.np_random.choice(self._starts))
        return self._cell, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in 0..3, got {action!r}")
        cell, reward, terminated = self._dynamics.step(
            torch.tensor([self._cell]),
            torch.tensor([int(action)]),
            torch.tensor([self.np_random.random()], dtype=torch.float32),
        )
        self._cell = int(cell[0])
        return self._cell, float(reward[0]), bool(terminated[0]), False, {}

    def render(self) -> str | None:
        if self.render_mode == "ansi":
            return self.model.render_text(agent=self._cell)
        return None
