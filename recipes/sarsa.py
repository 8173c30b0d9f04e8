"""Tabular SARSA (Rummery & Niranjan 1994) on the grid maze: on-policy TD control.

The update uses the next action the epsilon-greedy policy actually takes,

    Q(s, a) += alpha * (r + gamma (1 - terminated) Q(s', a') - Q(s, a)),

so its collector (``WithNextActions``) steps the env itself: choose a in s, step, choose a' in
s' (the action the next step will take), then the update, then the next step.
``env.step_and_maybe_reset`` resets finished mazes; for them a' is drawn in the final cell s'
(it only matters for a truncated episode, where SARSA bootstraps). Same table, step sizes,
averaging of repeated pairs and exact Q* as ``q_learning.py``. SARSA learns the value of its
epsilon-greedy policy, so its Q approaches Q* only as epsilon decays; the summary reports
max |Q - Q*| and whether the greedy policy is optimal.

    python recipes/sarsa.py
    python recipes/sarsa.py --slip 0.2
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rlpipe.config import TabularControlOptions
from rlpipe.harness import parse, run

RECIPE = "sarsa"


@dataclass
class Options(TabularControlOptions):
    eps_end: float = 0.01
    """Final exploration rate (SARSA's Q tends to Q* as epsilon goes to 0)."""
    eps_frames: int = 150_000
    """Frames over which epsilon decays linearly."""


if __name__ == "__main__":
    cfg = parse(Options, doc=__doc__)  # --help and a bad option answer before torch

import functools
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential

from rlpipe import losses
from rlpipe.td_control import tabular_control, tabular_update


class WithNextActions:
    """A collector of one step of every env at a time, each transition with the action the
    policy takes next, ``("next", "action")``: chosen in s' before the update of (s, a), as
    SARSA's a' is (in the final cell for an env that has just finished, which is reset)."""

    def __init__(self, env: Any, policy: Any, *, total_frames: int) -> None:
        self.env, self.policy, self.total_frames = env, policy, total_frames

    def __iter__(self) -> Iterator[TensorDictBase]:
        with torch.no_grad():
            td = self.policy(self.env.reset())
        for _ in range(0, self.total_frames, self.env.batch_size.numel()):
            with torch.no_grad():
                td, root = self.env.step_and_maybe_reset(td)
                self.policy(root)
                done = td.get(("next", "done")).squeeze(-1)
                next_action = root.get("action").clone()
                if done.any():
                    final = self.policy(td.get("next").select("observation").clone())
                    next_action[done] = final.get("action")[done]
                td.set(("next", "action"), next_action)
            yield td
            td = root

    def shutdown(self) -> None:
        """Nothing to stop: the env steps in this process."""


def main(cfg: Options) -> dict[str, Any]:
    """Train tabular SARSA; return the summary (also written to summary.json)."""
    setup = tabular_control(cfg, RECIPE)
    trainer, exploration = setup.trainer, setup.exploration
    policy = TensorDictSequential(setup.qnet, exploration)
    loss = losses.sarsa(setup.qnet, gamma=cfg.gamma)
    collector = functools.partial(WithNextActions, setup.env, policy)
    with trainer:
        for td in trainer.batches(collector, cfg.num_envs):
            with trainer.time("update"), torch.no_grad():
                stats = tabular_update(cfg, td, loss, setup.optimizer, exploration, trainer.frames)
            trainer.step(td, stats, updates=1)
    return setup.finish()


if __name__ == "__main__":
    run(main, cfg)
