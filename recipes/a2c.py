"""A2C: synchronous advantage actor-critic, the one-process counterpart of A3C.

``--num-envs`` environments step together for ``--t-max`` steps; the batch gets n-step targets
(``--targets nstep``, A3C's, bootstrapped from V(s_T) unless terminated) or GAE, and one
gradient step of the A2C composition

    PolicyGradient + value_coef * ValueLoss - entropy_coef * Entropy

updates actor and critic. The collector holds the same policy object, so the next batch is
collected with the new weights.

    python recipes/a2c.py
    python recipes/a2c.py --env CartPole-v1
    python recipes/a2c.py --env cartpole-swingup --targets gae --total-frames 2000000
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from rlpipe.config import CollectorOptions, EnvDefaults, EnvOptions
from rlpipe.harness import parse, run, setup
from rlpipe.options import NON_NEGATIVE, POSITIVE, UNIT, check_layers, check_positive

ENV_DEFAULTS: EnvDefaults = {
    "cartpole": {"total_frames": 1_000_000, "action_repeat": 2},
    "cartpole-balance": {"total_frames": 400_000},
    "cartpole-balance_sparse": {"total_frames": 400_000},
    "cartpole-swingup": {"total_frames": 2_000_000},
    "CartPole-v1": {"total_frames": 200_000},
    "maze": {"total_frames": 50_000},
}
"""On the cart-pole tasks each action holds for 2 control steps, as in a3c.py; the evidence
for each value is in docs/experiments.md (A2C)."""


@dataclass
class Options(EnvOptions, CollectorOptions):
    """A2C's hyperparameters; the env, budget, run directory and collector are the shared
    groups'."""

    num_envs: int = 16
    """Environments stepped together; a batch is num_envs * t_max frames."""
    t_max: int = 8
    """Steps per env per update: the n of the n-step targets."""
    targets: Literal["nstep", "gae"] = "nstep"
    """nstep: A3C's n-step returns; gae: generalised advantage estimation (--lmbda)."""
    gamma: Annotated[float, UNIT] = 0.99
    """Discount factor in [0, 1]."""
    lmbda: Annotated[float, UNIT] = 0.95
    """GAE's lambda in [0, 1] (--targets gae only)."""
    lr: Annotated[float, POSITIVE] = 2e-3
    """Learning rate."""
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    """rmsprop (alpha 0.99, as a3c.py's) or adam."""
    eps: Annotated[float | None, POSITIVE] = None
    """The optimizer's epsilon (default: 1e-5 for rmsprop, as in A3C; 1e-8, torch's, for
    adam)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the actor's and the critic's networks."""
    init: Literal["default", "orthogonal"] = "orthogonal"
    """How the actor's and critic's weights start: orthogonal (gain sqrt(2), the policy's last
    layer 0.01 so that it starts near uniform, the critic's 1; zero biases) or default
    (PyTorch's)."""
    value_coef: Annotated[float, NON_NEGATIVE] = 0.5
    """Weight of the critic's squared error."""
    entropy_coef: Annotated[float, NON_NEGATIVE] = 0.01
    """Weight of the entropy bonus, as in a3c.py: it keeps the policy exploring until the
    critic is useful."""
    max_grad_norm: Annotated[float, POSITIVE] = 0.5
    """Clip each update's gradient to this global norm."""
    reward_scale: Annotated[float, POSITIVE] = 0.1
    """Multiply rewards by this before forming the targets, so the critic fits values of order
    10 rather than 100 (as a3c.py's); logged returns are unscaled."""
    eval_every: int = 20_000
    """Evaluate the deterministic policy every this many frames."""

    def check(self) -> None:
        super().check()
        check_positive(self, "num_envs", "t_max")
        check_layers(self.hidden)


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)  # --help and a bad option answer before torch

from rlpipe import losses
from rlpipe.collectors import make_collector
from rlpipe.estimators import NStepEstimator, gae, scale_rewards
from rlpipe.models import ActorCritic, fast_policy
from rlpipe.optim import clip_grad_norm, make_optimizer
from rlpipe.run_envs import make_envs
from rlpipe.trainer import Trainer


def main(cfg: Options) -> dict[str, Any]:
    """Train A2C; return the summary (also written to summary.json in the run directory)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    env, eval_env = make_envs(cfg, cfg.num_envs)
    model = ActorCritic(env, cfg.hidden, cfg.init).to(cfg.device)
    actor, critic = model.actor, model.critic
    params = list(model.parameters())
    optimizer = make_optimizer(params, cfg.optimizer, lr=cfg.lr, eps=cfg.eps)
    estimator = (
        NStepEstimator(gamma=cfg.gamma, critic=critic)
        if cfg.targets == "nstep"
        else gae(gamma=cfg.gamma, lmbda=cfg.lmbda, critic=critic)
    )
    loss = losses.a2c(actor, critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef)
    state = {"model": model, "optimizer": optimizer}
    trainer = Trainer("a2c", cfg, state=state, eval_policy=fast_policy(actor), eval_env=eval_env)
    frames_per_batch = cfg.num_envs * cfg.t_max
    collector = functools.partial(
        make_collector, cfg, env, fast_policy(actor), frames_per_batch=frames_per_batch
    )
    with trainer:
        for batch in trainer.batches(collector, frames_per_batch):
            with trainer.time("update"):
                estimator(scale_rewards(batch, cfg.reward_scale))  # R_t or GAE, A_t
                out = loss(batch)
                optimizer.zero_grad(set_to_none=True)
                losses.total(out).backward()
                grad_norm = clip_grad_norm(params, cfg.max_grad_norm)
                optimizer.step()
            stats = {**losses.metrics(out), "train/grad_norm": float(grad_norm)}
            trainer.step(batch, stats, updates=1)
    return trainer.finish()


if __name__ == "__main__":
    run(main, cfg)
