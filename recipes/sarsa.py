"""Tabular SARSA (Rummery & Niranjan 1994) on the grid maze: on-policy TD control.

The update uses the next action the epsilon-greedy policy actually takes,

    Q(s, a) += alpha * (r + gamma (1 - terminated) Q(s', a') - Q(s, a)),

so the loop is written with the env's own step: choose a in s, step, choose a' in s' (the
action the next step will take), update, move on. ``env.step_and_maybe_reset`` resets finished
mazes; for them a' is drawn in the final cell s' (it only matters for a truncated episode,
where SARSA bootstraps). Same table, step sizes, averaging of repeated pairs and exact Q* as
``q_learning.py``. SARSA learns the value of its epsilon-greedy policy, so its Q approaches Q*
only as epsilon decays; the summary reports max |Q - Q*| and whether the greedy policy is
optimal.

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

import torch
from tensordict.nn import TensorDictSequential

from rlpipe import losses
from rlpipe.td_control import tabular_control, tabular_update


def main(cfg: Options) -> dict[str, Any]:
    """Train tabular SARSA; return the summary (also written to summary.json)."""
    setup = tabular_control(cfg, RECIPE)
    env, trainer, exploration = setup.env, setup.trainer, setup.exploration
    policy = TensorDictSequential(setup.qnet, exploration)
    loss = losses.sarsa(setup.qnet, gamma=cfg.gamma)
    with trainer, torch.no_grad():
        td = policy(env.reset())
        while trainer.remaining:
            with trainer.time("collect"):
                td, root = env.step_and_maybe_reset(td)
                policy(root)
                done = td.get(("next", "done")).squeeze(-1)
                next_action = root.get("action").clone()
                if done.any():
                    final = policy(td.get("next").select("observation").clone())
                    next_action[done] = final.get("action")[done]
                td.set(("next", "action"), next_action)
            with trainer.time("update"):
                stats = tabular_update(cfg, td, loss, setup.optimizer, exploration, trainer.frames)
            trainer.step(td, stats, updates=1)
            td = root
    return setup.finish()


if __name__ == "__main__":
    run(main, cfg)
