"""Tabular Q-learning (Watkins 1989) on the grid maze, checked against the exact Q*.

The Q-table is ``rlpipe.models.make_q_table``: a bias-free linear map of the one-hot cell, so
one SGD step of size alpha on the ``half_mse`` TD loss is the tabular update

    Q(s, a) += alpha * (r + gamma (1 - terminated) max_a' Q(s', a') - Q(s, a)).

``--num-envs`` mazes each take one epsilon-greedy step per collection (TorchRL's
``EGreedyModule``; the collector is ``local_collector``'s, TorchRL ``Collector``'s batches on
the maze's arrays); transitions of the same (s, a) in one batch are averaged
(``rlpipe.tabular.pair_weights``), so every pair gets at most one update of size alpha per
step. alpha decays linearly from ``--alpha`` to ``--alpha-end`` over the run. Q* comes from
value iteration on the maze's exact model; the log and summary report max |Q - Q*| and whether
the greedy policy is optimal.

    python recipes/q_learning.py
    python recipes/q_learning.py --slip 0.2 --total-frames 1000000
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from rlpipe.config import TabularControlOptions
from rlpipe.harness import parse, run

RECIPE = "q_learning"


@dataclass
class Options(TabularControlOptions):
    """Q-learning's options: the maze, step sizes and exploration (see --help)."""


if __name__ == "__main__":
    cfg = parse(Options, doc=__doc__)  # --help and a bad option answer before torch

from tensordict.nn import TensorDictSequential

from rlpipe import losses
from rlpipe.collectors import local_collector
from rlpipe.td_control import tabular_control, tabular_update


def main(cfg: Options) -> dict[str, Any]:
    """Train tabular Q-learning; return the summary (also written to summary.json)."""
    setup = tabular_control(cfg, RECIPE)
    trainer, exploration = setup.trainer, setup.exploration
    loss = losses.q_learning(setup.qnet, gamma=cfg.gamma)
    policy = TensorDictSequential(setup.qnet, exploration)
    collector = functools.partial(local_collector, setup.env, policy, frames_per_batch=cfg.num_envs)
    with trainer:
        for batch in trainer.batches(collector, cfg.num_envs):
            with trainer.time("update"):
                stats = tabular_update(
                    cfg, batch.reshape(-1), loss, setup.optimizer, exploration, trainer.frames
                )
            trainer.step(batch, stats, updates=1)
    return setup.finish()


if __name__ == "__main__":
    run(main, cfg)
