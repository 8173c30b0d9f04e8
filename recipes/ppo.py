"""PPO: proximal policy optimisation (Schulman et al. 2017), clipped or with an adaptive KL penalty.

Each iteration collects ``--num-envs * --steps-per-env`` frames with the current policy, computes
GAE advantages and value targets once, then runs ``--epochs`` passes of shuffled minibatches
over the batch, minimising

    --variant clip:  ClippedSurrogate(epsilon) + value_coef * ValueLoss - entropy_coef * Entropy
    --variant kl:    Surrogate + KLPenalty(beta, adapted towards target_kl)
                     + value_coef * ValueLoss - entropy_coef * Entropy

(``rlpipe.losses.ppo_clip`` / ``ppo_kl``). The ratio's denominator is the behaviour policy's
``action_log_prob`` and the KL's old distribution is rebuilt from the parameters the collector
stored, so the batch is never re-evaluated under the old weights.

    python recipes/ppo.py
    python recipes/ppo.py --env CartPole-v1
    python recipes/ppo.py --env cartpole-swingup --variant kl
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from rlpipe.config import (
    ActorCriticOptions,
    CollectorOptions,
    EnvDefaults,
    EnvOptions,
    IntrinsicOptions,
    ScheduleOptions,
)
from rlpipe.harness import parse, run, setup
from rlpipe.options import NON_NEGATIVE, POSITIVE, UNIT, OptionError, Range, check_positive
from rlpipe.processes.forkserver import fork_worker_server

ENV_DEFAULTS: EnvDefaults = {
    "*": {"total_frames": 50_000, "lr_schedule": "constant", "collector_backend": "process"},
    "cartpole": {"total_frames": 1_000_000, "discrete_actions": 5},
    "cartpole-balance": {"total_frames": 500_000, "collector_backend": "pipelined"},
    "cartpole-swingup": {"total_frames": 800_000, "action_repeat": 4, "lr_schedule": "cooldown"},
    "cartpole-swingup_sparse": {
        "total_frames": 2_000_000,
        "action_repeat": 4,
        "lr_schedule": "cooldown",
    },
    "CartPole-v1": {
        "total_frames": 150_000,
        "lr_schedule": "linear",
        "collector_backend": "pipelined",
    },
}
"""Budgets, action repeats, learning-rate schedules and where the pipelined collector is the
default: the evidence for each is in docs/experiments.md (PPO)."""


@dataclass
class Options(
    IntrinsicOptions,
    ScheduleOptions,
    EnvOptions,
    CollectorOptions,
    ActorCriticOptions,
):
    eval_every: int = 20_000
    """Evaluate the deterministic policy every this many frames."""
    collector_backend: Literal["process", "pipelined", "ray"] | None = None
    """process: collect in this process; pipelined: in one worker process, the next batch with
    the weights halfway through the epochs on the last, while this one finishes them (each
    batch is then half an update behind the weights that learn on it, and the clipped
    surrogate is the decoupled one, clipped around the update's starting policy), and the
    periodic evaluations in another, at a lower priority (default: per env, below); ray:
    collector workers are Ray actors (TorchRL's Ray backend), on a local Ray instance or the
    cluster at --ray-address."""
    variant: Literal["clip", "kl"] = "clip"
    """clip: the clipped surrogate; kl: the surrogate with an adaptive KL penalty."""
    num_envs: int = 16
    """Environments stepped together."""
    steps_per_env: int = 64
    """Steps each env takes per iteration; a batch is num_envs * steps_per_env frames."""
    epochs: int = 4
    """Passes over each batch."""
    minibatch_size: int = 256
    """Frames per gradient step; must divide the batch."""
    lmbda: Annotated[float, UNIT] = 0.95
    """GAE's lambda in [0, 1]."""
    lr: float = 1e-3
    """Adam's learning rate."""
    epsilon: Annotated[float, Range(0.0, 1.0, low_open=True, high_open=True)] = 0.2
    """Clip range of the probability ratio (--variant clip), in (0, 1)."""
    beta: Annotated[float, NON_NEGATIVE] = 1.0
    """Initial KL penalty weight (--variant kl)."""
    target_kl: Annotated[float, POSITIVE] = 0.01
    """KL the penalty's weight is adapted towards (--variant kl)."""
    normalize_advantage: bool = True
    """Standardise the advantages of each batch (mean 0, std 1)."""
    reward_scale: float = 0.1
    """Multiply rewards by this before GAE, so the critic fits values of order 10 rather than
    100; logged returns are unscaled."""
    discrete_actions: int | None = None
    """cartpole-* only: act with K evenly spaced force levels in [-1, 1] (PPO's default: 5 on
    every task); 0: the continuous force."""

    def check(self) -> None:
        super().check()
        check_positive(self, "num_envs", "steps_per_env", "epochs", "minibatch_size")
        batch = self.num_envs * self.steps_per_env
        if batch % self.minibatch_size:
            raise OptionError(
                f"--minibatch-size {self.minibatch_size} must divide the batch of --num-envs * "
                f"--steps-per-env = {batch} frames"
            )


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)  # --help and a bad option answer before torch

import torch
from torchrl.envs import EnvBase

from rlpipe import losses
from rlpipe.collectors import make_collector
from rlpipe.estimators import gae, scale_rewards
from rlpipe.exploration import INTRINSIC_REWARD, RND, add_intrinsic_advantage
from rlpipe.models import ActorCritic, fast_policy, make_critic, observation_size
from rlpipe.optim import clip_grad_norm, make_optimizer, set_lr
from rlpipe.run_envs import make_envs
from rlpipe.schedules import LearningRate
from rlpipe.trainer import Trainer

PROXIMAL = "proximal_log_prob"
"""The batch entry of the policy's log-probabilities at the start of an update, which the
clipped surrogate clips around when the batch was collected half an update before
(``--collector-backend pipelined``)."""


def make_model(env: EnvBase, cfg: Options) -> ActorCritic:
    """The actor and the critic on ``--device``; with ``--intrinsic rnd`` also the RND networks
    (``model.rnd``) and the intrinsic returns' critic (``model.critic_int``)."""
    model = ActorCritic(env, cfg.hidden, cfg.init)
    if cfg.intrinsic == "rnd":
        model.rnd = RND(observation_size(env), hidden=cfg.hidden, gamma=cfg.intrinsic_gamma)
        model.critic_int = make_critic(env, hidden=cfg.hidden, init=cfg.init)
    return model.to(cfg.device)


def make_loss(model: ActorCritic, cfg: Options) -> losses.LossSum:
    """PPO's loss on ``model.actor`` and ``model.critic``; with ``--intrinsic rnd`` plus the
    regressions of ``model.critic_int`` and of ``model.rnd``'s predictor."""
    actor, critic = model.actor, model.critic
    common = {"value_coef": cfg.value_coef, "entropy_coef": cfg.entropy_coef}
    if cfg.variant == "clip":
        proximal = PROXIMAL if cfg.collector_backend == "pipelined" else None
        loss = losses.ppo_clip(actor, critic, epsilon=cfg.epsilon, proximal_key=proximal, **common)
    else:
        loss = losses.ppo_kl(actor, critic, beta=cfg.beta, target_kl=cfg.target_kl, **common)
    if cfg.intrinsic == "rnd":
        value_int = losses.ValueLoss(
            model.critic_int, name="value_int", target_key="value_target_int"
        )
        loss = loss + cfg.value_coef * value_int + cfg.rnd_coef * losses.Distillation(model.rnd)
    return loss


def main(cfg: Options) -> dict[str, Any]:
    """Train PPO; return the summary (also written to summary.json in the run directory)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    env, eval_env = make_envs(cfg, cfg.num_envs)
    model = make_model(env, cfg)
    actor, critic = model.actor, model.critic
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(trained, "adam", lr=cfg.lr, eps=cfg.eps, fused=True)
    lr = LearningRate.of(cfg)
    advantage = gae(gamma=cfg.gamma, lmbda=cfg.lmbda, critic=critic)
    intrinsic_advantage = None
    if cfg.intrinsic == "rnd":
        intrinsic_advantage = gae(
            gamma=cfg.intrinsic_gamma, lmbda=cfg.lmbda, critic=model.critic_int
        )
    loss = make_loss(model, cfg)
    pipelined = cfg.collector_backend == "pipelined"
    trainer = Trainer(
        "ppo",
        cfg,
        state={"model": model, "optimizer": optimizer, "loss": loss},
        eval_policy=fast_policy(actor),
        eval_env=eval_env,
        background_eval=pipelined,
    )
    frames_per_batch = cfg.num_envs * cfg.steps_per_env
    collector = functools.partial(
        make_collector, cfg, env, fast_policy(actor), frames_per_batch=frames_per_batch
    )
    with trainer:
        for batch in trainer.batches(collector, frames_per_batch):
            set_lr(optimizer, lr(trainer.frames))
            with trainer.time("update"):
                stats = update(
                    batch,
                    advantage,
                    loss,
                    model,
                    optimizer,
                    cfg,
                    intrinsic_advantage,
                    halfway=trainer.collector.update_policy_weights_ if pipelined else None,
                )
            stats["train/lr"] = optimizer.param_groups[0]["lr"]
            trainer.step(batch, stats, updates=steps(cfg))
    return trainer.finish(lr_schedule=cfg.lr_schedule)


def steps(cfg: Options) -> int:
    """Gradient steps per iteration."""
    return cfg.epochs * (cfg.num_envs * cfg.steps_per_env // cfg.minibatch_size)


def update(
    batch: Any,
    advantage: Any,
    loss: losses.LossSum,
    model: ActorCritic,
    optimizer: torch.optim.Optimizer,
    cfg: Options,
    intrinsic_advantage: Any = None,
    halfway: Callable[[], None] | None = None,
) -> dict[str, float]:
    """GAE on the batch (with ``--intrinsic rnd`` plus the intrinsic advantage), then
    ``epochs`` passes of minibatch steps (``halfway()`` called after half of them: a pipelined
    collector then collects the next batch with these weights while the rest run), then the KL
    penalty's adaptation (``--variant kl``); the last step's metrics."""
    scale_rewards(batch, cfg.reward_scale)
    intrinsic: dict[str, float] = {}
    with torch.no_grad():
        advantage(batch)
        if intrinsic_advantage is not None:
            add_intrinsic_advantage(batch, model.rnd, intrinsic_advantage, cfg.intrinsic_coef)
            intrinsic["train/intrinsic_reward"] = batch.get(INTRINSIC_REWARD).mean().item()
    flat = batch.reshape(-1)
    losses.set_proximal(loss, flat)
    if cfg.normalize_advantage:
        adv = flat.get("advantage")
        flat.set("advantage", (adv - adv.mean()) / adv.std().clamp_min(1e-8))
    for epoch in range(cfg.epochs):
        if halfway is not None and epoch == cfg.epochs // 2:
            halfway()
        # One gather of the batch per epoch; each minibatch is then a slice of it (the same
        # rows as indexing the batch per minibatch, at less cost).
        shuffled = flat[torch.randperm(flat.numel(), device=flat.device)]
        for start in range(0, flat.numel(), cfg.minibatch_size):
            out = loss(shuffled[start : start + cfg.minibatch_size])
            optimizer.zero_grad(set_to_none=True)
            losses.total(out).backward()
            grad_norm = clip_grad_norm(model.parameters(), cfg.max_grad_norm)
            optimizer.step()
    adapted = losses.adapt_penalties(loss, flat)
    return {**losses.metrics(out), "train/grad_norm": float(grad_norm), **adapted, **intrinsic}


if __name__ == "__main__":
    if cfg.collector_backend == "pipelined":
        fork_worker_server()  # the collector's worker starts from a copy of this process
    run(main, cfg)
