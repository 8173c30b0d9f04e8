"""Monte Carlo and TD(0) evaluation of a fixed policy on the grid maze, against the exact V^pi.

Both methods learn a table V(s) from the same episodes (each iteration plays one whole episode
in each of ``--num-envs`` mazes):

    Monte Carlo:  V(s_t) += alpha * (G_t - V(s_t))                     (every visit)
    TD(0):        V(s_t) += alpha * (r_t + gamma (1 - terminated) V(s_{t+1}) - V(s_t))

The targets come from ``rlpipe.estimators`` (``MonteCarloEstimator``, TorchRL's TD(0)) and the
step from ``ValueLoss(loss="half_mse")`` with SGD on a one-hot linear table. With
``--alpha-schedule visits`` (default) each visit of a cell moves its value by N(s)^-power,
N(s) its visits so far: power 1 (``--mc-power``'s default) makes Monte Carlo's V(s) exactly the
average of the returns seen from s; TD(0) converges far faster with a slower decay
(``--td-power`` 0.85; polynomial steps, Even-Dar & Mansour 2003). With ``linear``, visits of
a cell in one batch are averaged and alpha decays linearly from ``--alpha`` to
``--alpha-end``. Episodes are
truncated at ``--max-steps`` (a truncated return would bias Monte Carlo; at 1000 steps under
the random policy practically none is).
The policy is epsilon-greedy on Q* (``--policy epsilon-optimal``, default) or uniform random
(``--policy random``); its exact V^pi solves (I - gamma P_pi) V = R_pi. The log holds both
methods' max |V - V^pi| against frames and episodes.

    python recipes/td_evaluation.py
    python recipes/td_evaluation.py --policy random --total-frames 2000000 --slip 0.2
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal

from rlpipe.config import MazeOptions
from rlpipe.harness import parse, run, setup
from rlpipe.options import FRACTION, UNIT, Range, check_positive

RECIPE = "td_evaluation"


STEP_POWER = Range(0.5, 1.0, low_open=True)
"""(0.5, 1]: the exponents of N(s)^-power that make the step sizes sum to infinity and their squares
not (Robbins-Monro)."""


@dataclass
class Options(MazeOptions):
    total_frames: int = 300_000
    """Environment steps (of the episodes used) to learn from."""
    eval_every: int = 10_000
    """Compare both tables with V^pi every this many frames."""
    num_envs: int = 32
    """Episodes per iteration, played side by side."""
    policy: Literal["random", "epsilon-optimal"] = "epsilon-optimal"
    """The policy evaluated: epsilon-greedy on Q* (--epsilon), or uniform random (its returns
    vary far more: both methods need several times the frames)."""
    epsilon: Annotated[float, UNIT] = 0.2
    """Exploration of --policy epsilon-optimal, in [0, 1]."""
    max_steps: int = 1000
    """Truncate episodes after this many steps."""
    alpha_schedule: Literal["visits", "linear"] = "visits"
    """visits: a visit's step is N(s)^-power; linear: from --alpha to --alpha-end."""
    mc_power: Annotated[float, STEP_POWER] = 1.0
    """Monte Carlo's step decay exponent in (0.5, 1] (1: the sample average)."""
    td_power: Annotated[float, STEP_POWER] = 0.85
    """TD(0)'s step decay exponent in (0.5, 1]."""
    alpha: Annotated[float, FRACTION] = 0.2
    """Initial step size in (0, 1] (--alpha-schedule linear)."""
    alpha_end: Annotated[float, FRACTION] = 0.005
    """Step size at the end of the run, in (0, 1] (--alpha-schedule linear)."""

    def check(self) -> None:
        super().check()
        check_positive(self, "num_envs", "max_steps")


if __name__ == "__main__":
    cfg = parse(Options, doc=__doc__)  # --help and a bad option answer before torch

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ValueOperator

from rlpipe import losses
from rlpipe.estimators import MonteCarloEstimator, td0
from rlpipe.models import observation_size
from rlpipe.optim import set_lr
from rlpipe.run_envs import make_run_env
from rlpipe.schedules import linear
from rlpipe.tabular import pair_weights, policy_evaluation, value_iteration
from rlpipe.trainer import Trainer


class TablePolicy(nn.Module):
    """Samples ``a ~ pi(.|s)`` from a fixed ``[S, A]`` table of a one-hot cell."""

    probabilities: torch.Tensor

    def __init__(self, probabilities: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("probabilities", probabilities.float())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        rows = self.probabilities[observation.argmax(-1)]
        return torch.multinomial(rows.reshape(-1, rows.shape[-1]), 1).reshape(rows.shape[:-1])


def fixed_policy(cfg: Options, model: Any) -> torch.Tensor:
    """``[S, A]`` action probabilities of the evaluated policy."""
    n_states, n_actions = model.R.shape
    uniform = torch.full((n_states, n_actions), 1.0 / n_actions, dtype=torch.float64)
    if cfg.policy == "random":
        return uniform
    star = value_iteration(model.P, model.R, model.terminal, gamma=cfg.gamma)
    greedy = nn.functional.one_hot(star.policy, n_actions).double()
    return (1 - cfg.epsilon) * greedy + cfg.epsilon * uniform


class VisitCounts(nn.Module):
    """How often each cell has been visited; ``add`` counts a batch's cells and returns each
    sample's N(s) after it."""

    counts: torch.Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("counts", torch.zeros(size, dtype=torch.float64))

    def add(self, cells: torch.Tensor) -> torch.Tensor:
        self.counts.index_add_(0, cells, torch.ones_like(cells, dtype=torch.float64))
        return self.counts[cells]


def value_table(size: int) -> ValueOperator:
    table = nn.Linear(size, 1, bias=False)
    nn.init.zeros_(table.weight)
    return ValueOperator(table, in_keys=["observation"])


def values(table: ValueOperator) -> torch.Tensor:
    return next(table.parameters()).detach()[0].double().cpu()


def main(cfg: Options) -> dict[str, Any]:
    """Evaluate the fixed policy by MC and TD(0); return the summary (also in summary.json)."""
    cfg = setup(cfg)
    env = make_run_env(cfg, "train", cfg.num_envs, max_steps=cfg.max_steps)
    model = env.base_env.model
    pi = fixed_policy(cfg, model)
    exact = policy_evaluation(model.P, model.R, model.terminal, pi, gamma=cfg.gamma).V
    actor = TensorDictModule(TablePolicy(pi), in_keys=["observation"], out_keys=["action"])
    tables = nn.ModuleDict(
        {"mc": value_table(observation_size(env)), "td0": value_table(observation_size(env))}
    )
    estimators = {
        "mc": MonteCarloEstimator(gamma=cfg.gamma),
        "td0": td0(gamma=cfg.gamma, critic=tables["td0"]),
    }
    updates = {name: losses.ValueLoss(tables[name], loss="half_mse") for name in tables}
    optimizer = torch.optim.SGD(tables.parameters(), lr=cfg.alpha)
    visits = VisitCounts(observation_size(env))

    def errors() -> dict[str, float]:
        return {
            f"{name}_max_abs_error": float((values(tables[name]) - exact).abs().max())
            for name in tables
        } | {"episodes": trainer.counters["episodes"]}

    trainer = Trainer(
        RECIPE,
        cfg,
        state={"tables": tables, "optimizer": optimizer, "visits": visits},
        eval_policy=actor,
        eval_env=None,
        counters={"episodes": 0},
        extra_eval=errors,
    )
    with trainer:
        while trainer.remaining:
            with trainer.time("collect"), torch.no_grad():
                rollout = env.rollout(
                    cfg.max_steps, actor, break_when_any_done=False, break_when_all_done=True
                )
            with trainer.time("update"):
                done = rollout.get(("next", "done"))
                valid = ((done.long().cumsum(-2) - done.long()) == 0).squeeze(-1)
                targets = {}
                for name, estimator in estimators.items():
                    with torch.no_grad():
                        estimator(rollout)
                    targets[name] = rollout.get("value_target")[valid]
                batch = rollout[valid]
                cells = batch.get("observation").argmax(-1)
                weights = {}
                if cfg.alpha_schedule == "visits":
                    seen = visits.add(cells)
                    in_batch = pair_weights(cells)
                    for name, power in (("mc", cfg.mc_power), ("td0", cfg.td_power)):
                        weights[name] = torch.minimum(seen.pow(-power), in_batch)
                    set_lr(optimizer, 1.0)
                else:
                    weights = dict.fromkeys(tables, pair_weights(cells))
                    fraction = trainer.frames / cfg.total_frames
                    set_lr(optimizer, linear(cfg.alpha, cfg.alpha_end, fraction))
                optimizer.zero_grad(set_to_none=True)
                stats = {}
                for name, update in updates.items():
                    batch.set("value_target", targets[name])
                    batch.set(losses.SAMPLE_WEIGHT, weights[name])
                    out = update(batch)
                    out["loss_value"].backward()
                    stats[f"loss/{name}"] = out["loss_value"].item()
                optimizer.step()
            trainer.counters["episodes"] += cfg.num_envs
            trainer.step(batch, stats, updates=1)
    final = errors()
    return trainer.finish(
        policy=cfg.policy,
        mc_max_abs_error=final["mc_max_abs_error"],
        td0_max_abs_error=final["td0_max_abs_error"],
        episodes=trainer.counters["episodes"],
        v_exact=exact.tolist(),
        v_mc=values(tables["mc"]).tolist(),
        v_td0=values(tables["td0"]).tolist(),
    )


if __name__ == "__main__":
    run(main, cfg)
