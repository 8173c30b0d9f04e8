"""A3C: asynchronous advantage actor-critic (Mnih et al. 2016, Algorithm S3).

Each worker copies the global weights, collects t_max steps of its envs, forms n-step returns
bootstrapped from the critic (at truncation too, never at termination),

    R_t = r_t + gamma r_{t+1} + ... + gamma^(k-1) r_{t+k-1} + gamma^k (1 - terminated) V(s_{t+k}),

and the gradient of ``PolicyGradient + value_coef * ValueLoss - entropy_coef * Entropy`` with
A_t = R_t - V(s_t), which it applies to the global network through an optimizer whose
statistics are shared too, without a lock. Rewards are scaled by ``--reward-scale`` before
R_t is formed; on the cart-pole tasks each action holds for ``--action-repeat`` control steps.
A worker that dies is replaced, up to ``--max-restarts`` times. recipes/ga3c.py makes the same
update on one learner, fed by workers that only collect. The loop is each worker's
(``hogwild_worker``), not a trainer's batches: the learner only counts what the workers report,
evaluates and checkpoints (``train_hogwild``).

    python recipes/a3c.py
    python recipes/a3c.py --env CartPole-v1 --total-frames 300000
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal

from envs.registry import GOALS
from rlpipe.config import (
    EnvDefaults,
    EnvOptions,
    ScheduleOptions,
    WorkerOptions,
)
from rlpipe.harness import parse, run, setup
from rlpipe.options import (
    NON_NEGATIVE,
    POSITIVE,
    UNIT,
    OptionError,
    check_layers,
    check_positive,
)

ENV_DEFAULTS: EnvDefaults = {
    "*": {"total_frames": 400_000, "lr_schedule": "cooldown", "lr_at_goal": 0.3},
    "cartpole": {"action_repeat": 2},
    **{env_id: {"lr_drop_at": goal} for env_id, goal in GOALS.items()},
}
ENV_DEFAULTS["cartpole-swingup_sparse"].update(total_frames=5_000_000, action_repeat=4)
"""Budgets and action repeats; the learning rate drops once an evaluation reaches the env's
goal (its record's). The evidence is in docs/experiments.md (A3C)."""


@dataclass
class Options(ScheduleOptions, EnvOptions, WorkerOptions):
    """A3C's hyperparameters; the env, budget, run directory, workers and the learning rate's
    schedule are the shared groups'."""

    envs_per_worker: int = 16
    """Environments a worker steps together; an update sees envs_per_worker * t_max frames."""
    t_max: int = 8
    """Steps per worker batch: the n of the n-step returns."""
    gamma: Annotated[float, UNIT] = 0.99
    """Discount factor in [0, 1]."""
    lr: Annotated[float, POSITIVE] = 1.5e-3
    """Learning rate of the optimizer the workers share."""
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    """rmsprop (alpha 0.99, the paper's), or adam."""
    eps: Annotated[float | None, POSITIVE] = None
    """The optimizer's epsilon (default: 1e-5 for rmsprop, as in A3C; 1e-8, torch's, for
    adam)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the actor's and the critic's networks."""
    init: Literal["default", "orthogonal"] = "orthogonal"
    """orthogonal: weights of gain sqrt(2), the policy's last layer 0.01 and the critic's 1,
    zero biases; default: PyTorch's."""
    value_coef: Annotated[float, NON_NEGATIVE] = 0.5
    """Weight of the critic's squared error."""
    entropy_coef: Annotated[float, NON_NEGATIVE] = 0.01
    """Weight of the entropy bonus."""
    max_grad_norm: Annotated[float, POSITIVE] = 0.5
    """Clip each worker's gradient to this global norm."""
    reward_scale: Annotated[float, POSITIVE] = 0.1
    """Rewards are multiplied by this before the returns are formed, so the critic fits small
    values (logged returns are unscaled)."""
    eval_every: int = 25_000
    """Evaluate the global network's deterministic policy every this many frames while the run
    approaches its goal (see --eval-near)."""
    eval_every_far: int | None = 100_000
    """Evaluate only every this many frames while the run is far from its goal: before the
    workers' episodes return --eval-near of it, and after an evaluation has reached it (the
    final evaluation, on --final-eval-episodes, still judges the policy the run ends with)."""
    eval_near: Annotated[float, UNIT] = 0.5
    """The fraction of the env's goal the workers' episodes must return before evaluations run
    every --eval-every frames."""

    def check(self) -> None:
        if self.device.split(":")[0] == "cuda":
            raise OptionError(
                f"--device {self.device}: A3C's learner and workers run on the CPU and share "
                "the weights in CPU memory; ppo.py and a2c.py train on a GPU"
            )
        super().check()
        check_positive(self, "envs_per_worker", "t_max")
        check_layers(self.hidden)


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)  # --help and a bad option answer before torch

import functools
import time

import torch

from rlpipe import losses
from rlpipe.collectors import local_collector
from rlpipe.estimators import NStepEstimator, scale_rewards
from rlpipe.models import ActorCritic, fast_policy
from rlpipe.optim import SharedOptimizerState, clip_grad_norm, make_optimizer, set_lr
from rlpipe.processes.forkserver import fork_worker_server
from rlpipe.processes.hogwild import WorkerCounts, train_hogwild
from rlpipe.run_envs import action_repeat, env_seed, make_eval_env, make_run_env
from rlpipe.schedules import LearningRate
from rlpipe.trainer import Trainer


def make_worker_env(cfg: Options, rank: int, generation: int = 0) -> Any:
    """Worker ``rank``'s batch of envs; ``generation`` counts the workers replaced before it."""
    return make_run_env(cfg, "worker", cfg.envs_per_worker, rank=rank, generation=generation)


def gradients(
    params: list[torch.Tensor],
    batch: Any,
    estimator: NStepEstimator,
    loss: losses.LossSum,
    cfg: Options,
) -> tuple[Any, torch.Tensor]:
    """The actor-critic gradient of one batch, in ``params``' ``.grad`` (earlier ones
    dropped, not accumulated), clipped to ``--max-grad-norm``; the loss terms and the norm."""
    estimator(scale_rewards(batch, cfg.reward_scale))  # R_t, A_t = R_t - V(s_t)
    out = loss(batch)
    for parameter in params:
        parameter.grad = None
    losses.total(out).backward()
    return out, clip_grad_norm(params, cfg.max_grad_norm)


def hogwild_worker(
    cfg: Options,
    global_model: ActorCritic,
    shared_state: SharedOptimizerState,
    counts: WorkerCounts,
    *,
    rank: int,
    generation: int,
    stop: Any,
) -> None:
    """Algorithm S3, one actor-learner thread (a process here)."""
    env = make_worker_env(cfg, rank, generation)
    local = ActorCritic(env, cfg.hidden)
    estimator = NStepEstimator(gamma=cfg.gamma, critic=local.critic)
    loss = losses.a2c(
        local.actor, local.critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef
    )
    theta, theta_local = list(global_model.parameters()), list(local.parameters())
    optimizer = make_optimizer(theta, cfg.optimizer, lr=cfg.lr, eps=cfg.eps, shared=shared_state)
    lr = LearningRate.of(cfg)
    batch_frames = cfg.envs_per_worker * cfg.t_max
    batches = iter(local_collector(env, fast_policy(local.actor), frames_per_batch=batch_frames))
    while not stop.is_set():
        with torch.no_grad():
            torch._foreach_copy_(theta_local, theta)  # theta' <- theta
        tick = time.perf_counter()
        batch = next(batches)  # t_max steps of each env with pi(a | s; theta')
        collected = time.perf_counter()
        gradients(theta_local, batch, estimator, loss, cfg)  # d theta', d theta'_v
        for parameter, local_parameter in zip(theta, theta_local, strict=True):
            parameter.grad = local_parameter.grad
        set_lr(optimizer, lr(counts.frames(), float(counts.best_return)))
        optimizer.step()  # theta <- theta - lr * d theta, on the shared statistics
        counts.add(rank, batch, seconds=(collected - tick, time.perf_counter() - collected))


def main(cfg: Options) -> dict[str, Any]:
    """Train A3C; return the summary (also written to summary.json in the run directory)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    eval_env = make_eval_env(cfg, cfg.eval_episodes)
    model = ActorCritic(eval_env, cfg.hidden, cfg.init).share_memory()
    shared_state = SharedOptimizerState(model.parameters(), cfg.optimizer)
    trainer = Trainer(
        "a3c",
        cfg,
        state={"model": model, "optimizer": shared_state},
        eval_policy=fast_policy(model.actor),
        eval_env=eval_env,
        counters={"worker_restarts": 0},
    )
    counts = WorkerCounts.create(cfg.workers, trainer.frames)
    lr = LearningRate.of(cfg)
    if trainer.remaining:
        with trainer:  # --workers hogwild_workers, each replaced when it dies
            train_hogwild(
                trainer,
                hogwild_worker,
                (cfg, model, shared_state, counts),
                counts,
                workers=cfg.workers,
                max_restarts=cfg.max_restarts,
                seed=functools.partial(env_seed, cfg, "worker"),
                version=model.version,
                metrics=lambda: {"train/lr": lr(counts.frames(), trainer.best_return)},
            )
    return trainer.finish(
        lr_schedule=cfg.lr_schedule,
        workers=cfg.workers,
        action_repeat=action_repeat(cfg),
        worker_restarts=int(trainer.counters["worker_restarts"]),
        **counts.times(),  # a worker's seconds collecting, updating
    )


if __name__ == "__main__":
    fork_worker_server()  # the workers start from a copy of this process, its imports done
    run(main, cfg)
