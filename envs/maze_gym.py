"""The grid maze as a Gymnasium environment, registered as ``rlpipe/Maze-v0``.

Other libraries can train on it with ``gymnasium.make("rlpipe/Maze-v0", slip=0.2)`` after
``import envs``. Transitions are sampled from the exact model ``P`` of ``envs.maze.MazeModel``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym

from envs.maze import MazeModel

GYM_ID = "rlpipe/Maze-v0"


class MazeGymEnv(gym.Env[Any, Any]):
    """Observation: the cell index, ``Discrete(S)``; action: ``Discrete(4)``, up/down/left/right.

    Keyword arguments are those of ``envs.maze.MazeEnv``; ``render_mode="ansi"`` renders text.
    Truncation comes from Gymnasium's ``max_episode_steps``.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012 (gymnasium's API)

    def __init__(
        self,
        *,
        layout: str | Path | None = None,
        slip: float = 0.0,
        step_reward: float = -1.0,
        goal_reward: float = 10.0,
        pit_reward: float = -10.0,
        start: str | tuple[int, int] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.model = MazeModel.from_layout(
            layout,
            slip=slip,
            step_reward=step_reward,
            goal_reward=goal_reward,
            pit_reward=pit_reward,
        )
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Discrete(self.model.num_states)
        self.action_space = gym.spaces.Discrete(self.model.num_actions)
        self._starts = self.model.start_cells(start)
        self._P = self.model.P.numpy()
        self._R = self.model.R.numpy()
        self._terminal = self.model.terminal.numpy()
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
        s = self._cell
        reward = float(self._R[s, action])
        if self._terminal[s]:
            return s, reward, True, False, {}
        self._cell = int(self.np_random.choice(self.model.num_states, p=self._P[s, action]))
        return self._cell, reward, False, False, {}

    def render(self) -> str | None:
        if self.render_mode == "ansi":
            return self.model.render_text(agent=self._cell)
        return None


def register() -> None:
    """Register ``rlpipe/Maze-v0`` with Gymnasium (idempotent)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="envs.maze_gym:MazeGymEnv")
