"""What tabular Q-learning and SARSA share: the mazes, Q*, the Q-table, its exploration, its
SGD optimizer and the run's ``Trainer`` (``tabular_control``), one tabular TD step on a batch
(``tabular_update``), and the comparison with Q* the summary reports (``TabularControl.finish``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule

from rlpipe import losses
from rlpipe.config import TabularControlOptions
from rlpipe.exploration import anneal
from rlpipe.harness import setup as setup_run
from rlpipe.models import make_q_table
from rlpipe.optim import set_lr
from rlpipe.run_envs import make_eval_env, make_run_env
from rlpipe.schedules import linear
from rlpipe.tabular import TabularSolution, compare_q, pair_weights, q_table, value_iteration
from rlpipe.trainer import Trainer


@dataclass
class TabularControl:
    """What tabular Q-learning and SARSA start from: the training maze, the exact model and its
    Q*, a zero Q-table, the epsilon-greedy exploration module, an SGD optimizer (its step size
    is alpha) and the run's ``Trainer``, which evaluates the greedy policy and logs max
    |Q - Q*| at each evaluation."""

    env: EnvBase
    model: Any
    star: TabularSolution
    qnet: Any
    exploration: EGreedyModule
    optimizer: torch.optim.Optimizer
    trainer: Trainer = field(init=False)

    def compare(self) -> dict[str, float]:
        return compare_q(q_table(self.qnet), self.star, self.model.terminal)

    def finish(self) -> dict[str, Any]:
        """The trainer's summary, with the final comparison with Q* and the Q-table."""
        return self.trainer.finish(**self.compare(), q_table=q_table(self.qnet).tolist())


def tabular_control(cfg: TabularControlOptions, recipe: str) -> TabularControl:
    """Check ``cfg`` (an ``OptionError`` naming a bad value), seed every RNG and build what
    ``recipe``'s run starts from."""
    cfg = setup_run(cfg)
    env = make_run_env(cfg, "train", cfg.num_envs)
    model = env.base_env.model
    qnet = make_q_table(env)
    exploration = EGreedyModule(
        env.action_spec,
        eps_init=cfg.eps_start,
        eps_end=cfg.eps_end,
        annealing_num_steps=cfg.eps_frames,
    )
    optimizer = torch.optim.SGD(qnet.parameters(), lr=cfg.alpha)
    star = value_iteration(model.P, model.R, model.terminal, gamma=cfg.gamma)
    setup = TabularControl(env, model, star, qnet, exploration, optimizer)
    setup.trainer = Trainer(
        recipe,
        cfg,
        state={"qnet": qnet, "exploration": exploration, "optimizer": optimizer},
        eval_policy=qnet,
        eval_env=make_eval_env(cfg, cfg.eval_episodes),
        extra_eval=setup.compare,
    )
    return setup


def tabular_update(
    cfg: TabularControlOptions,
    batch: TensorDictBase,
    loss: Any,
    optimizer: torch.optim.Optimizer,
    exploration: EGreedyModule,
    frames: int,
) -> dict[str, float]:
    """One tabular TD step on a flat batch of transitions: repeated (cell, action) pairs
    averaged, alpha decayed linearly by ``frames``, then epsilon annealed; the step's metrics."""
    cells = batch.get("observation").argmax(-1)
    batch.set(losses.SAMPLE_WEIGHT, pair_weights(torch.stack([cells, batch.get("action")], -1)))
    alpha = linear(cfg.alpha, cfg.alpha_end, frames / cfg.total_frames)
    set_lr(optimizer, alpha)
    with torch.enable_grad():
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        losses.total(out).backward()
    optimizer.step()
    anneal(exploration, batch.numel())
    return {**losses.metrics(out), "train/alpha": alpha, "train/epsilon": exploration.eps.item()}
