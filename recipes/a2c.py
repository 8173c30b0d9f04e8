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

from dataclasses import dataclass
from typing import Any, Literal

from torch import nn

from rlpipe import losses
from rlpipe.collectors import (
    CollectorOptions,
    check_backend,
    env_batches,
    make_collector,
)
from rlpipe.config import (
    ActorCriticOptions,
    EnvDefaults,
    EnvOptions,
    check_actor_critic,
    check_env_options,
    env_defaults_help,
    make_envs,
    whole_batches,
    with_env_defaults,
)
from rlpipe.estimators import NStepEstimator, gae
from rlpipe.models import fast_policy, make_critic, make_policy
from rlpipe.optim import make_optimizer
from rlpipe.options import check_positive, check_range, cli
from rlpipe.trainer import Trainer, prepare

RECIPE = "a2c"

ENV_DEFAULTS: EnvDefaults = {
    "cartpole": {"total_frames": 1_000_000, "action_repeat": 2},
    "cartpole-balance": {"total_frames": 400_000},
    "cartpole-balance_sparse": {"total_frames": 400_000},
    "cartpole-swingup": {"total_frames": 2_000_000},
    "CartPole-v1": {"total_frames": 200_000},
    "maze": {"total_frames": 50_000},
}
"""On the cart-pole tasks each action holds for 2 control steps, as in a3c.py. On
cartpole-balance_sparse seed 0 held 1000 from 100k frames to 540k (docs/experiments.md)."""


@dataclass
class Options(EnvOptions, CollectorOptions, ActorCriticOptions):
    eval_every: int = 20_000
    """Evaluate the deterministic policy every this many frames."""
    num_envs: int = 16
    """Environments stepped together; a batch is num_envs * t_max frames."""
    t_max: int = 8
    """Steps per env per update: the n of the n-step targets."""
    targets: Literal["nstep", "gae"] = "nstep"
    """nstep: A3C's n-step returns; gae: generalised advantage estimation (--lmbda)."""
    lmbda: float = 0.95
    """GAE's lambda in [0, 1] (--targets gae only)."""
    lr: float = 2e-3
    """Learning rate."""
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    """rmsprop (alpha 0.99) or adam, both with eps 1e-5 (rlpipe.optim, as a3c.py's)."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus (0.01, as a3c.py: without it seeds 0 and 2 of
    cartpole-balance stalled at 543 and 575; with it they reached 950; 0.02 ended lower,
    960-975 instead of 985-992: docs/experiments.md)."""
    init: Literal["default", "orthogonal"] = "orthogonal"
    """How the actor's and critic's weights start: orthogonal (gain sqrt(2), the policy's last
    layer 0.01 so that it starts near uniform, the critic's 1; zero biases) or default
    (PyTorch's). On cartpole-balance 10 of 10 seeds reached 950 within 30 s with orthogonal
    weights (median 140k frames), 9 of 10 with default ones (180k): docs/experiments.md."""
    reward_scale: float = 0.1
    """Multiply rewards by this before forming the targets, so the critic fits values of 10-20
    rather than 100-200 (as a3c.py's; with it and the action repeat of 2, 9 of 10 seeds of
    cartpole-balance reached 950 within 30 s, where 7 of 10 reached it at all before; on
    CartPole-v1 10 of 10 reached 475 within 7 s, 7 of 10 before: docs/experiments.md); logged
    returns are unscaled."""


def check(cfg: Options) -> None:
    check_backend(cfg)
    check_env_options(cfg)
    check_positive(cfg, "num_envs", "t_max")
    check_actor_critic(cfg)
    check_range("lmbda", cfg.lmbda, low=0.0, high=1.0)


def main(cfg: Options) -> dict[str, Any]:
    """Train A2C; return the summary (also written to summary.json in the run directory)."""
    cfg = with_env_defaults(cfg, ENV_DEFAULTS)
    check(cfg)
    prepare(cfg)
    env, eval_env = make_envs(cfg, cfg.num_envs)
    actor = make_policy(env, hidden=cfg.hidden, init=cfg.init)
    critic = make_critic(env, hidden=cfg.hidden, init=cfg.init)
    model = nn.ModuleDict({"actor": actor, "critic": critic}).to(cfg.device)
    params = list(model.parameters())
    optimizer = make_optimizer(params, cfg.optimizer, lr=cfg.lr)
    estimator = (
        NStepEstimator(gamma=cfg.gamma, critic=critic)
        if cfg.targets == "nstep"
        else gae(gamma=cfg.gamma, lmbda=cfg.lmbda, critic=critic)
    )
    loss = losses.a2c(actor, critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef)
    state = {"model": model, "optimizer": optimizer}
    trainer = Trainer(RECIPE, cfg, state=state, eval_policy=fast_policy(actor), eval_env=eval_env)
    if trainer.remaining:
        collector = make_collector(
            cfg,
            env,
            fast_policy(actor),
            frames_per_batch=cfg.num_envs * cfg.t_max,
            total_frames=whole_batches(trainer.remaining, cfg.num_envs * cfg.t_max),
        )
        with trainer:
            for batch in trainer.timed(env_batches(collector), "collect"):
                with trainer.time("update"):
                    out, grad_norm = losses.actor_critic_gradients(
                        params, batch, estimator, loss, cfg
                    )
                    optimizer.step()
                stats = {**losses.metrics(out), "train/grad_norm": float(grad_norm)}
                trainer.step(batch, stats, updates=1)
        collector.shutdown()
    return trainer.finish()


if __name__ == "__main__":
    cli(main, Options, description=f"{__doc__}\n{env_defaults_help(ENV_DEFAULTS)}")
