"""What tabular Q-learning and SARSA share: the mazes, Q*, the Q-table and its exploration
(``tabular_control``), and one tabular TD step on a batch (``tabular_update``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule

from rlpipe import losses
from rlpipe.config import TabularControlOptions, make_maze
from rlpipe.models import make_q_table
from rlpipe.schedules import linear
from rlpipe.tabular import pair_weights, value_iteration


@dataclass
class TabularControl:
    """What tabular Q-learning and SARSA start from: training and evaluation mazes, the exact
    model and its Q*, a zero Q-table and the epsilon-greedy exploration module."""

    env: EnvBase
    eval_env: EnvBase
    model: Any
    star: Any
    qnet: Any
    exploration: Any


def tabular_control(cfg: TabularControlOptions) -> TabularControl:
    env = make_maze(cfg, cfg.num_envs, cfg.seed)
    model = env.base_env.model
    return TabularControl(
        env=env,
        eval_env=make_maze(cfg, cfg.eval_episodes, cfg.seed + 10**6),
        model=model,
        star=value_iteration(model.P, model.R, model.terminal, gamma=cfg.gamma),
        qnet=make_q_table(env),
        exploration=EGreedyModule(
            env.action_spec,
            eps_init=cfg.eps_start,
            eps_end=cfg.eps_end,
            annealing_num_steps=cfg.eps_frames,
        ),
    )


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
    batch.set("_weight", pair_weights(torch.stack([cells, batch.get("action")], -1)))
    alpha = linear(cfg.alpha, cfg.alpha_end, frames / cfg.total_frames)
    optimizer.param_groups[0]["lr"] = alpha
    with torch.enable_grad():
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        losses.total(out).backward()
    optimizer.step()
    exploration.step(batch.numel())
    return {**losses.metrics(out), "train/alpha": alpha, "train/epsilon": exploration.eps.item()}
