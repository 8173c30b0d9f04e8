"""REINFORCE (Williams 1992) with causality and an optional baseline.

Each iteration plays one whole episode in each of ``--num-envs`` environments (a TorchRL
rollout that stops when every env has finished its first episode; steps an env takes after
its episode ended are masked out). Every step is weighted by its return-to-go (causality: a
reward never credits actions taken after it),

    A_t = G_t - b(s_t),   G_t = r_t + gamma r_{t+1} + ... (to the end of the episode)

with ``--baseline none`` (b = 0), ``mean`` (the batch's mean return-to-go) or ``critic`` (a
learned V(s), regressed on G_t by ``reinforce_with_critic``), and one gradient step on
``PolicyGradient`` follows. REINFORCE is Monte Carlo: it needs whole episodes, so its
collector (``WholeEpisodes``) delivers rollouts rather than fixed-size batches, which cut
episodes.

    python recipes/reinforce.py
    python recipes/reinforce.py --baseline mean --env maze
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from rlpipe.config import EnvDefaults, EnvOptions, LearnerOptions
from rlpipe.harness import parse, run, setup
from rlpipe.options import NON_NEGATIVE, check_positive

ENV_DEFAULTS: EnvDefaults = {
    "CartPole-v1": {"total_frames": 500_000},
    "cartpole": {"total_frames": 1_000_000},
    "maze": {"total_frames": 50_000},
}


@dataclass
class Options(EnvOptions, LearnerOptions):
    env: str = "CartPole-v1"
    """Environment id: maze, cartpole-balance, cartpole-balance_sparse, cartpole-swingup,
    cartpole-swingup_sparse or CartPole-v1."""
    eval_every: int = 25_000
    """Evaluate the deterministic policy every this many frames."""
    num_envs: int = 16
    """Episodes per iteration, played side by side."""
    baseline: Literal["none", "mean", "critic"] = "critic"
    """What is subtracted from the return-to-go: nothing, its batch mean, or a learned V(s)."""
    lr: float = 1e-3
    """Adam's learning rate."""
    value_coef: Annotated[float, NON_NEGATIVE] = 0.5
    """Weight of the critic's squared error (--baseline critic)."""
    normalize_advantage: bool = True
    """Divide each batch's advantages by their standard deviation (a step size, not a
    baseline: the mean is left in)."""

    def check(self) -> None:
        super().check()
        check_positive(self, "num_envs")


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)  # --help and a bad option answer before torch

import torch
from tensordict import TensorDictBase
from torch import nn

from rlpipe import losses
from rlpipe.estimators import MonteCarloEstimator
from rlpipe.models import fast_policy, make_critic, make_policy
from rlpipe.optim import make_optimizer
from rlpipe.run_envs import episode_limit, make_envs
from rlpipe.trainer import Trainer


def first_episodes(rollout: TensorDictBase) -> torch.Tensor:
    """``[N, T, 1]`` mask of each row's steps up to and including its first ``done``."""
    done = rollout.get(("next", "done"))
    return (done.long().cumsum(-2) - done.long()) == 0


class WholeEpisodes:
    """A collector of whole episodes: each batch a TorchRL rollout of every env until each has
    finished its first episode (``episode_limit`` steps at most), its ``valid`` entry marking
    the steps of those episodes; batches until ``total_frames`` valid steps are in."""

    def __init__(self, env: Any, policy: Any, *, max_steps: int, total_frames: int) -> None:
        self.env, self.policy, self.max_steps, self.total_frames = (
            env,
            policy,
            max_steps,
            total_frames,
        )

    def __iter__(self) -> Iterator[TensorDictBase]:
        frames = 0
        while frames < self.total_frames:
            with torch.no_grad():
                rollout = self.env.rollout(
                    self.max_steps,
                    self.policy,
                    break_when_any_done=False,
                    break_when_all_done=True,
                    auto_cast_to_device=True,
                )
            rollout.set("valid", first_episodes(rollout))
            frames += int(rollout.get("valid").sum())
            yield rollout

    def shutdown(self) -> None:
        """Nothing to stop: the rollouts run in this process."""


def main(cfg: Options) -> dict[str, Any]:
    """Train REINFORCE; return the summary (also written to summary.json in the run directory)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    env, eval_env = make_envs(cfg, cfg.num_envs)
    actor = make_policy(env, hidden=cfg.hidden)
    modules = {"actor": actor}
    if cfg.baseline == "critic":
        critic = make_critic(env, hidden=cfg.hidden)
        modules["critic"] = critic
        estimator = MonteCarloEstimator(gamma=cfg.gamma, baseline=critic)
        loss = losses.reinforce_with_critic(actor, critic, value_coef=cfg.value_coef)
    else:
        estimator = MonteCarloEstimator(gamma=cfg.gamma, baseline=cfg.baseline, mask_key="valid")
        loss = losses.reinforce(actor)
    model = nn.ModuleDict(modules).to(cfg.device)
    optimizer = make_optimizer(model.parameters(), "adam", lr=cfg.lr, eps=cfg.eps)
    state = {"model": model, "optimizer": optimizer}
    trainer = Trainer(
        "reinforce", cfg, state=state, eval_policy=fast_policy(actor), eval_env=eval_env
    )
    episodes = functools.partial(
        WholeEpisodes, env, fast_policy(actor), max_steps=episode_limit(cfg)
    )
    with trainer:
        for rollout in trainer.batches(episodes, frames_per_batch=1):
            with trainer.time("update"):
                estimator(rollout)
                batch = rollout[rollout.get("valid").squeeze(-1)].to(cfg.device)
                if cfg.normalize_advantage:
                    adv = batch.get("advantage")
                    batch.set("advantage", adv / adv.std().clamp_min(1e-8))
                out = loss(batch)
                optimizer.zero_grad(set_to_none=True)
                losses.total(out).backward()
                optimizer.step()
            trainer.step(batch, losses.metrics(out), updates=1)
    return trainer.finish()


if __name__ == "__main__":
    run(main, cfg)
