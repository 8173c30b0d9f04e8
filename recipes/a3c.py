"""A3C: asynchronous advantage actor-critic (Mnih et al. 2016, Algorithm S3).

Each worker collects t_max steps, forms n-step returns bootstrapped from the critic,

    R_t = r_t + gamma r_{t+1} + ... + gamma^(k-1) r_{t+k-1} + gamma^k (1 - terminated) V(s_{t+k}),

and the global actor-critic minimises the A2C composition
``PolicyGradient + value_coef * ValueLoss - entropy_coef * Entropy`` with A_t = R_t - V(s_t).
The learner scales rewards by ``--reward-scale`` before forming R_t; on the cart-pole tasks each
action holds for ``--action-repeat`` (default 2) control steps.

Two modes share the model, estimator and loss:
- ``hogwild`` (default): the chapter's algorithm as written. Workers pull the global weights,
  collect (``rlpipe.collectors.local_collector``: TorchRL's ``Collector``'s batches on plain
  tensors), compute gradients locally and step a shared optimizer
  (statistics and step count in shared memory) on the shared global network, without a lock.
- ``collector``: TorchRL's ``MultiAsyncCollector`` runs the workers; the learner consumes each
  batch as soon as any worker delivers it and steps. The workers act with the learner's
  parameters in shared memory, so each step reaches them at once (``--weight-sync push`` also
  waits for every worker's acknowledgement). With ``--collector-backend ray`` the workers are
  Ray actors (TorchRL's Ray collector, on this machine or a cluster) and each gets the weights
  by TorchRL's Ray weight sync before its next batch. Every batch carries the policy version it
  was collected with (``train/staleness``).

    python recipes/a3c.py
    python recipes/a3c.py --mode collector --workers 2
    python recipes/a3c.py --mode collector --collector-backend ray --ray-address auto --workers 8
    python recipes/a3c.py --env CartPole-v1 --total-frames 300000
"""

from __future__ import annotations

import sys

from rlpipe.workerserver import exit_with, start_worker_server

if __name__ == "__main__" and not {"-h", "--help"} & set(sys.argv[1:]):
    start_worker_server()

import functools
import os
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from rlpipe import losses
from rlpipe.checkpoint import seed_everything
from rlpipe.collectors import (
    CollectorBackendOptions,
    WorkerCounts,
    WorkerDied,
    WorkerPool,
    async_workers,
    check_backend,
    local_collector,
)
from rlpipe.config import (
    ActorCriticOptions,
    CooldownOption,
    EnvDefaults,
    EnvOptions,
    action_repeat,
    check_actor_critic,
    check_cooldown,
    check_env_options,
    env_defaults_help,
    env_seed,
    make_eval_env,
    make_run_env,
    whole_batches,
    with_env_defaults,
)
from rlpipe.estimators import NStepEstimator
from rlpipe.models import ActorCritic, VersionedPolicy, fast_policy
from rlpipe.optim import SharedOptimizerState, make_optimizer, set_lr
from rlpipe.options import OptionError, check_literals, check_positive, check_range, cli
from rlpipe.schedules import learning_rate
from rlpipe.trainer import Trainer, prepare

RECIPE = "a3c"

ENV_DEFAULTS: EnvDefaults = {
    "cartpole": {"total_frames": 400_000, "action_repeat": 2, "lr_drop_at": 950.0},
    "cartpole-swingup": {"lr_drop_at": 850.0},
    "cartpole-swingup_sparse": {
        "total_frames": 5_000_000,
        "action_repeat": 4,
        "lr_drop_at": 850.0,
    },
    "CartPole-v1": {"total_frames": 400_000, "lr_drop_at": 475.0},
    "maze": {"total_frames": 400_000},
}
"""On the cart-pole tasks each action holds for 2 control steps (20 ms); on
cartpole-swingup_sparse for 4 (40 ms): with 2 and 400k frames no seed of 5 evaluated above
12; with 4, 10 of 10 reached 500 within 1.5M and the final return's IQM rose with the
budget: 715 at 1.5M, 797 at 3M, 825 at 5M (10 seeds each; docs/experiments.md). The learning
rate drops (``--lr-at-goal``) at the returns the seed counts judge by: 950 on cartpole-balance
(round 3c), 475 on CartPole-v1."""


@dataclass
class Options(CooldownOption, EnvOptions, CollectorBackendOptions, ActorCriticOptions):
    eval_every: int = 25_000
    """Evaluate the global network's deterministic policy every this many frames."""
    mode: Literal["collector", "hogwild"] = "hogwild"
    """hogwild: workers compute gradients and step a shared optimizer on the shared weights
    (the paper's); collector: TorchRL collector workers (processes or Ray actors) send batches
    to one learner."""
    workers: int = field(default_factory=lambda: max(2, os.cpu_count() or 2))
    """Worker processes (default: one per CPU core, at least 2)."""
    envs_per_worker: int = 16
    """Environments each worker steps as one batch (an update sees envs_per_worker * t_max
    frames)."""
    t_max: int = 8
    """Steps per worker batch: the n of the n-step returns."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this before the returns are formed (logged returns are
    unscaled)."""
    lr: float = 1.5e-3
    """Learning rate of the shared optimizer."""
    lr_schedule: Literal["constant", "linear", "cooldown"] = "cooldown"
    """cooldown: constant, then linearly to 0 over the last --lr-cooldown of the run; linear:
    to 0 over the whole run (the paper's); constant."""
    lr_at_goal: float = 0.3
    """Once an evaluation has returned --lr-drop-at or more, the learning rate is this fraction
    of what the schedule gives, in (0, 1] (1: no change)."""
    lr_drop_at: float | None = None
    """The evaluation return from which --lr-at-goal applies (default per env, below; on an
    env without one, never)."""
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    """rmsprop (alpha 0.99), or adam."""
    eps: float = 1e-5
    """The optimizer's epsilon, added to the root mean square it divides by."""
    init: Literal["default", "orthogonal"] = "orthogonal"
    """orthogonal: weights of gain sqrt(2), the policy's last layer 0.01 and the critic's 1,
    zero biases; default: PyTorch's."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus."""
    max_restarts: int = 3
    """How many times a dead worker is replaced (from the current weights) before the run
    stops with an error; logged as train/worker_restarts."""
    weight_sync: Literal["shared", "push"] = "shared"
    """Collector mode on processes: shared: workers act with the learner's parameters in
    shared memory; push: also send the weights after every update and wait for each worker's
    acknowledgement. Ray actors get the weights before each batch either way."""


def check(cfg: Options) -> None:
    if cfg.device.split(":")[0] == "cuda":
        raise OptionError(
            f"--device {cfg.device}: A3C's learner and workers run on the CPU and share the "
            "weights in CPU memory; ppo.py and a2c.py train on a GPU"
        )
    check_literals(cfg, ("mode", "optimizer", "weight_sync", "lr_schedule"))
    check_backend(cfg, actors=cfg.workers)
    check_env_options(cfg)
    if cfg.collector_backend == "ray" and cfg.mode == "hogwild":
        raise OptionError(
            "--collector-backend ray applies to --mode collector, got --mode hogwild (the "
            "default; add --mode collector): hogwild workers share memory with the learner, so "
            "they run on this machine"
        )
    if cfg.weight_sync == "push" and (cfg.mode != "collector" or cfg.collector_backend == "ray"):
        raise OptionError(
            f"--weight-sync push applies to --mode collector on the process backend, got --mode "
            f"{cfg.mode} --collector-backend {cfg.collector_backend} (hogwild workers pull the "
            "global weights before every batch; Ray actors get them by TorchRL's Ray sync)"
        )
    check_actor_critic(cfg)
    check_cooldown(cfg)
    check_range("lr_at_goal", cfg.lr_at_goal, low=0.0, high=1.0, low_open=True)
    check_range("eps", cfg.eps, low=0.0, low_open=True)
    check_positive(cfg, "workers", "envs_per_worker", "t_max")
    if cfg.max_restarts < 0:
        raise OptionError(f"--max-restarts must be >= 0, got {cfg.max_restarts}")


# ---- environment and model ---------------------------------------------------------------------


def make_worker_env(cfg: Options, rank: int, generation: int = 0) -> Any:
    """Worker ``rank``'s batch of envs; ``generation`` counts the workers replaced before it."""
    return make_run_env(cfg, "worker", cfg.envs_per_worker, rank=rank, generation=generation)


def make_loss(model: ActorCritic, cfg: Options) -> losses.LossSum:
    return losses.a2c(
        model.actor, model.critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef
    )


def scheduled_lr(cfg: Options, frames: int, dropped: bool) -> float:
    """``--lr`` on ``--lr-schedule`` after ``frames`` frames, times ``--lr-at-goal`` once an
    evaluation has returned ``--lr-drop-at`` (``dropped``, from ``lr_dropped``)."""
    lr = learning_rate(cfg.lr_schedule, cfg.lr, frames / cfg.total_frames, cfg.lr_cooldown)
    return lr * cfg.lr_at_goal if dropped else lr


def lr_dropped(cfg: Options, trainer: Trainer) -> bool:
    """Whether an evaluation so far (resumed runs included) has returned ``--lr-drop-at``."""
    return cfg.lr_drop_at is not None and trainer.best_return >= cfg.lr_drop_at


# ---- hogwild workers ---------------------------------------------------------------------------


def hogwild_worker(
    cfg: Options,
    global_model: ActorCritic,
    optimizer_state: SharedOptimizerState,
    counts: WorkerCounts,
    dropped: torch.Tensor,
    *,
    rank: int,
    generation: int,
    stop: Any,
    learner: int,
) -> None:
    """Pull global weights, collect t_max steps, push local gradients, step the shared optimizer
    (at the rate ``dropped`` says, the learner's flag), report to ``counts``; end when ``stop``
    is set or the ``learner`` process has ended."""
    exit_with(learner)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    seed_everything(env_seed(cfg, "worker", rank, generation))
    env = make_worker_env(cfg, rank, generation)
    local = ActorCritic(env, cfg.hidden)
    global_params = list(global_model.parameters())
    optimizer = make_optimizer(
        global_params, cfg.optimizer, lr=cfg.lr, eps=cfg.eps, shared=optimizer_state
    )
    estimator = NStepEstimator(gamma=cfg.gamma, critic=local.critic)
    loss = make_loss(local, cfg)
    collector = local_collector(
        env, fast_policy(local.actor), frames_per_batch=env.batch_size[0] * cfg.t_max
    )
    batches = iter(collector)
    local_params = list(local.parameters())
    while not stop.is_set():
        with torch.no_grad():
            for local_param, global_param in zip(local_params, global_params, strict=True):
                local_param.copy_(global_param)
        tick = time.perf_counter()
        batch = next(batches)
        collected = time.perf_counter()
        losses.actor_critic_gradients(local_params, batch, estimator, loss, cfg)
        for global_param, local_param in zip(global_params, local_params, strict=True):
            global_param.grad = local_param.grad
        set_lr(optimizer, scheduled_lr(cfg, counts.frames(), bool(dropped)))
        optimizer.step()
        counts.add(rank, batch)
        counts.add_seconds(rank, collected - tick, time.perf_counter() - collected)
    collector.shutdown()


# ---- the run -----------------------------------------------------------------------------------


def main(cfg: Options) -> dict[str, Any]:
    """Train A3C; return the summary (also written to summary.json in the run directory)."""
    cfg = with_env_defaults(cfg, ENV_DEFAULTS)
    check(cfg)
    prepare(cfg)
    eval_env = make_eval_env(cfg, cfg.eval_episodes)
    model = ActorCritic(eval_env, cfg.hidden, cfg.init)
    params = list(model.parameters())
    optimizer: torch.optim.Optimizer | SharedOptimizerState
    if cfg.mode == "hogwild":
        model.share_memory()
        optimizer = SharedOptimizerState(params, cfg.optimizer)
    else:
        optimizer = make_optimizer(params, cfg.optimizer, lr=cfg.lr, eps=cfg.eps)
    trainer = Trainer(
        RECIPE,
        cfg,
        state={"model": model, "optimizer": optimizer},
        eval_policy=fast_policy(model.actor),
        eval_env=eval_env,
        tags={"mode": cfg.mode},
        counters={"worker_restarts": 0},
    )
    counts = WorkerCounts.create(cfg.workers, trainer.frames) if cfg.mode == "hogwild" else None
    if trainer.remaining:
        with trainer:
            if isinstance(optimizer, SharedOptimizerState):
                assert counts is not None
                _run_hogwild(cfg, model, optimizer, trainer, counts)
            else:
                _run_collector(cfg, model, optimizer, trainer)
    return trainer.finish(
        mode=cfg.mode,
        lr_schedule=cfg.lr_schedule,
        workers=cfg.workers,
        action_repeat=action_repeat(cfg),
        worker_restarts=int(trainer.counters["worker_restarts"]),
        **(counts.times() if counts is not None else {}),
    )


def _run_collector(
    cfg: Options, model: ActorCritic, optimizer: torch.optim.Optimizer, trainer: Trainer
) -> None:
    """Train until the budget is spent, replacing the workers when one dies (up to
    ``--max-restarts`` times: neither TorchRL's ``MultiAsyncCollector`` nor its Ray collector
    can restart one worker, so a new collector, with new processes or Ray actors, starts from
    the learner's current weights and counters)."""
    while trainer.remaining:
        try:
            _collect(cfg, model, optimizer, trainer)
        except WorkerDied as died:
            trainer.record_restart(str(died), cfg.max_restarts)


def _collect(
    cfg: Options, model: ActorCritic, optimizer: torch.optim.Optimizer, trainer: Trainer
) -> None:
    """One collector's life: train on its batches until the budget is spent or a worker dies."""
    estimator = NStepEstimator(gamma=cfg.gamma, critic=model.critic)
    loss = make_loss(model, cfg)
    params = list(model.parameters())
    policy = VersionedPolicy(model)
    generation = int(trainer.counters["worker_restarts"])
    env_fns = [
        functools.partial(make_worker_env, cfg, rank, generation) for rank in range(cfg.workers)
    ]
    frames_per_batch = cfg.envs_per_worker * cfg.t_max
    with async_workers(
        cfg,
        env_fns,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=whole_batches(trainer.remaining, frames_per_batch),
    ) as collector:
        for batch in trainer.timed(collector, "wait"):
            with trainer.time("update"):
                versions = batch["policy_version"]
                out, grad_norm = losses.actor_critic_gradients(params, batch, estimator, loss, cfg)
                set_lr(optimizer, scheduled_lr(cfg, trainer.frames, lr_dropped(cfg, trainer)))
                optimizer.step()
                model.version.fill_(trainer.updates + 1)
                if cfg.weight_sync == "push":
                    collector.update_policy_weights_()
            metrics = None
            if trainer.log_due:
                metrics = {
                    **losses.metrics(out),
                    "train/staleness": (trainer.updates - versions.double()).mean().item(),
                    "train/batch_policy_version": versions.double().mean().item(),
                    "train/grad_norm": float(grad_norm),
                    "train/lr": optimizer.param_groups[0]["lr"],
                }
            trainer.step(batch, metrics, updates=1)


def _run_hogwild(
    cfg: Options,
    model: ActorCritic,
    optimizer: SharedOptimizerState,
    trainer: Trainer,
    counts: WorkerCounts,
) -> None:
    """Run the hogwild workers until the budget is spent, replacing any that dies; they
    report to ``counts``."""
    dropped = torch.tensor(lr_dropped(cfg, trainer)).share_memory_()

    def count() -> None:
        frames, updates, returns = counts.take()
        model.version.fill_(trainer.updates + updates)
        metrics = None
        if trainer.log_due:
            metrics = {
                "train/updates": float(trainer.updates + updates),
                "train/lr": scheduled_lr(cfg, counts.frames(), bool(dropped)),
            }
        trainer.step(None, metrics, frames=frames, updates=updates, returns=returns)
        dropped.fill_(lr_dropped(cfg, trainer))

    pool = WorkerPool(
        hogwild_worker,
        (cfg, model, optimizer, counts, dropped),
        workers=cfg.workers,
        generation=int(trainer.counters["worker_restarts"]),
    )
    try:
        while trainer.remaining:
            for rank, exit_code in pool.ended(timeout=0.2):
                died = f"hogwild worker {rank} died (exit code {exit_code})"
                pool.start(rank, trainer.record_restart(died, cfg.max_restarts))
            count()
    finally:
        pool.close()
    count()


if __name__ == "__main__":
    cli(main, Options, description=f"{__doc__}\n{env_defaults_help(ENV_DEFAULTS)}")
