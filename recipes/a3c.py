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

from rlpipe.workerserver import exit_with, start_worker_server, worker_context

if __name__ == "__main__" and not {"-h", "--help"} & set(sys.argv[1:]):
    start_worker_server()

import functools
import math
import multiprocessing.connection
import os
import signal
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

import envs
from rlpipe import losses
from rlpipe.checkpoint import seed_everything
from rlpipe.collectors import (
    CollectorBackendOptions,
    Watchdog,
    WorkerDied,
    async_collector,
    check_backend,
    local_collector,
    ray_collector,
    ray_worker_death,
    worker_seed,
)
from rlpipe.config import (
    ActorCriticOptions,
    CooldownOption,
    EnvOptions,
    action_repeat,
    check_actor_critic,
    check_cooldown,
    check_env_options,
    env_kwargs,
    whole_batches,
)
from rlpipe.estimators import NStepEstimator, scale_rewards
from rlpipe.models import Init, fast_policy, make_critic, make_policy
from rlpipe.optim import make_optimizer
from rlpipe.options import OptionError, check_literals, check_positive, check_range, cli
from rlpipe.schedules import cooldown
from rlpipe.trainer import Trainer, prepare

RECIPE = "a3c"


@dataclass
class Options(CooldownOption, EnvOptions, CollectorBackendOptions, ActorCriticOptions):
    default_action_repeat: ClassVar[int] = 2
    """On the cart-pole tasks each action holds for 2 control steps (20 ms): in sweeps here that
    halved the frames to eval >= 950 (its 10 ms steps make a 100-step horizon of gamma 0.99
    only 1 s of physics); 4 was too coarse to keep the cart centred."""

    total_frames: int = 400_000
    """Environment steps to train for, all workers together (with the action repeat, each is
    two control steps of the simulator)."""
    eval_every: int = 25_000
    """Evaluate the global network's deterministic policy every this many frames."""
    mode: Literal["collector", "hogwild"] = "hogwild"
    """hogwild: workers that each compute gradients and step a shared optimizer on shared
    weights (the paper's); collector: TorchRL MultiAsyncCollector workers, one learner (and the
    one that runs on Ray). Idle on cartpole-balance hogwild ran at 12.0k frames/s (median of 20
    seeds, all 20 reached 950 and held it, median 19.4 s), collector mode at 7.3k the next hour
    (10 of 10, 29.2 s): its workers wait for the learner to take each batch
    (docs/experiments.md, A3C round 6)."""
    workers: int = field(default_factory=lambda: max(2, os.cpu_count() or 2))
    """Worker processes (default: one per CPU core, at least 2)."""
    envs_per_worker: int = 16
    """Environments each worker steps as one batch (16: an update sees 128 frames; with 8 the
    default run stalled or fell back on more seeds, docs/experiments.md)."""
    t_max: int = 8
    """Steps per worker batch: the n of the n-step returns."""
    reward_scale: float = 0.1
    """The learner multiplies rewards by this before forming returns, so the critic fits values
    of 10-20 instead of 100-200 (cart-pole: up to 1 per control step, 2 per step with the action
    repeat, discounted by gamma 0.99); logged returns are unscaled."""
    lr: float = 1.5e-3
    """Learning rate of the shared optimizer."""
    lr_schedule: Literal["constant", "linear", "cooldown"] = "cooldown"
    """cooldown: constant, then linearly to 0 over the last --lr-cooldown of the run (the final
    policy then holds what the run reached); linear: anneal to 0 over the whole run, as the
    paper does (slower: more seeds stalled); constant."""
    lr_at_goal: float = 0.3
    """Once an evaluation has reached the env's goal (950 on cartpole-balance), the learning rate
    is this fraction of what the schedule gives, in (0, 1] (1: no change). Full-size RMSProp
    steps on a policy that already balances threw some runs off it (docs/experiments.md)."""
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    """rmsprop (alpha 0.99), or adam."""
    eps: float = 1e-5
    """The optimizer's epsilon, added to the root mean square of the gradients it divides by
    (the paper's shared RMSProp used 0.1: docs/experiments.md)."""
    init: Literal["default", "orthogonal"] = "orthogonal"
    """How the actor's and critic's weights start: orthogonal (gain sqrt(2), the policy's last
    layer 0.01 so that it starts near uniform, the critic's 1; zero biases) or default
    (PyTorch's). Idle on cartpole-balance, 20 of 20 seeds reached 950 and held it with
    orthogonal weights (median 19.7 s, 163k frames), 19 of 20 with default ones (26.0 s,
    200k): docs/experiments.md."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus (0.01 as in the paper: without it the policy's entropy fell
    to ~0.1 within 25k frames and 1 seed of 10 stalled, 2 of 5 with a core busy;
    docs/experiments.md)."""
    max_restarts: int = 3
    """How many times a dead worker is replaced before the run stops with an error (logged as
    train/worker_restarts; hogwild restarts the worker, collector mode starts a new collector,
    with new Ray actors on --collector-backend ray, from the current weights)."""
    weight_sync: Literal["shared", "push"] = "shared"
    """Collector mode: shared: workers act with the learner's parameters, which TorchRL's
    SharedMemWeightSyncScheme puts in shared memory, so every optimizer step reaches them at
    once; push: also call update_policy_weights_() after every update, a round trip to each
    worker that waits for its acknowledgement (about 5 ms per update with 2 workers here).
    With --collector-backend ray, the worker that delivered a batch always gets the weights by
    TorchRL's Ray weight sync before its next one."""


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
    seed = worker_seed(cfg, rank, generation)
    return envs.make_env(cfg.env, num_envs=cfg.envs_per_worker, seed=seed, **env_kwargs(cfg))


class ActorCritic(nn.Module):
    """The global network: an actor, a critic, and the update count their weights come from."""

    version: torch.Tensor

    def __init__(self, env: Any, hidden: tuple[int, ...], init: Init = "default") -> None:
        super().__init__()
        self.actor = make_policy(env, hidden=hidden, init=init)
        self.critic = make_critic(env, hidden=hidden, init=init)
        self.register_buffer("version", torch.zeros((), dtype=torch.int64))


class VersionedPolicy(TensorDictModuleBase):
    """The actor, writing the version of its weights into every step as ``policy_version``.

    It acts through ``fast_policy(actor)`` (the same parameters, a cheaper call per step), kept
    out of the module tree so the weights pushed to workers are the model's alone. The version
    is read before acting: workers' weights live in shared memory and can change during a step,
    so the tag is the oldest version the action may come from.
    """

    def __init__(self, model: ActorCritic) -> None:
        super().__init__()
        self.model = model
        self.__dict__["act"] = fast_policy(model.actor)
        self.in_keys = list(model.actor.in_keys)
        self.out_keys = [*model.actor.out_keys, "policy_version"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        version = self.model.version.expand(tensordict.batch_size).clone()
        self.act(tensordict)
        tensordict.set("policy_version", version)
        return tensordict


def make_loss(model: ActorCritic, cfg: Options) -> losses.LossSum:
    return losses.a2c(
        model.actor, model.critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef
    )


def shared_optimizer(
    params: list[nn.Parameter], cfg: Options, shared: list[dict[str, torch.Tensor]] | None = None
) -> torch.optim.Optimizer:
    """``rlpipe.optim.make_optimizer`` with ``--optimizer``, ``--lr`` and ``--eps``; ``shared``
    state if given: with ``shared`` (from ``shared_optimizer_state``), every process that builds
    the optimizer on the shared parameters updates the same statistics and step count, in
    shared memory."""
    optimizer = make_optimizer(params, cfg.optimizer, lr=cfg.lr, eps=cfg.eps)
    if shared is not None:
        for param, state in zip(params, shared, strict=True):
            optimizer.state[param] = state
    return optimizer


def scheduled_lr(cfg: Options, frames: int, goal_reached: bool) -> float:
    """The learning rate after ``frames`` frames: ``lr``, times ``1 - frames / total_frames``
    when annealed linearly (Mnih et al. 2016), or times ``remaining / (cooldown total_frames)``
    over the cooldown at the end; times ``--lr-at-goal`` once an evaluation reached the goal."""
    lr, fraction = cfg.lr, frames / cfg.total_frames
    if cfg.lr_schedule == "linear":
        lr *= max(0.0, 1.0 - fraction)
    elif cfg.lr_schedule == "cooldown":
        lr = cooldown(lr, fraction, cfg.lr_cooldown)
    return lr * cfg.lr_at_goal if goal_reached else lr


def set_lr(optimizer: torch.optim.Optimizer, cfg: Options, frames: int, goal_reached: bool) -> None:
    for group in optimizer.param_groups:
        group["lr"] = scheduled_lr(cfg, frames, goal_reached)


def shared_optimizer_state(params: list[nn.Parameter], kind: str) -> list[dict[str, torch.Tensor]]:
    """Optimizer statistics in shared memory: one step count and moment tensors per parameter."""
    names = ("square_avg",) if kind == "rmsprop" else ("exp_avg", "exp_avg_sq")
    states = []
    for p in params:
        state = {"step": torch.zeros(())}
        state.update({name: torch.zeros_like(p.data) for name in names})
        states.append({key: value.share_memory_() for key, value in state.items()})
    return states


def update(
    model: ActorCritic,
    batch: TensorDictBase,
    cfg: Options,
    estimator: NStepEstimator,
    loss: losses.LossSum,
) -> tuple[TensorDictBase, torch.Tensor]:
    """n-step targets and the A2C loss on one batch (rewards times ``reward_scale``); fills the
    model's gradients."""
    estimator(scale_rewards(batch, cfg.reward_scale))
    out = loss(batch)
    model.zero_grad(set_to_none=True)
    losses.total(out).backward()
    grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
    return out, grad_norm


def finished_returns(batch: TensorDictBase) -> list[float]:
    done = batch["next", "done"].squeeze(-1)
    return batch["next", "episode_reward"].squeeze(-1)[done].tolist()


# ---- hogwild workers ---------------------------------------------------------------------------


class SharedOptimizerState:
    """Hogwild's optimizer statistics in shared memory, as a ``Stateful`` for the checkpoints."""

    def __init__(self, params: list[nn.Parameter], kind: str) -> None:
        self.tensors = shared_optimizer_state(params, kind)

    def state_dict(self) -> list[dict[str, torch.Tensor]]:
        return [{k: v.clone() for k, v in s.items()} for s in self.tensors]

    def load_state_dict(self, state: list[dict[str, torch.Tensor]]) -> None:
        for target, saved in zip(self.tensors, state, strict=True):
            for key, value in saved.items():
                target[key].copy_(value)


@dataclass
class HogwildShared:
    """What the hogwild learner and workers share, each slot written by one process only, so a
    worker killed at any instruction leaves nothing locked: per-worker frame and update counts
    (``counts[rank] = (frames, updates)``, the learner sums them) and the mean return of the
    episodes each worker finished last (``returns[rank]``, NaN until it finishes one); and,
    written by the learner, whether an evaluation has reached the goal (``goal_reached``)."""

    counts: torch.Tensor
    returns: torch.Tensor
    goal_reached: torch.Tensor
    start_frames: int

    @classmethod
    def create(cls, workers: int, start_frames: int, goal_reached: bool) -> HogwildShared:
        return cls(
            counts=torch.zeros(workers, 2, dtype=torch.int64).share_memory_(),
            returns=torch.full((workers,), float("nan"), dtype=torch.float64).share_memory_(),
            goal_reached=torch.tensor(goal_reached).share_memory_(),
            start_frames=start_frames,
        )

    def frames(self) -> int:
        return self.start_frames + int(self.counts[:, 0].sum())


def hogwild_worker(
    rank: int,
    cfg: Options,
    global_model: ActorCritic,
    optimizer_state: list[dict[str, torch.Tensor]],
    shared: HogwildShared,
    stop: Any,
    learner: int,
    generation: int = 0,
) -> None:
    """Pull global weights, collect t_max steps, push local gradients, step the shared optimizer;
    end when ``stop`` is set or the ``learner`` process has ended."""
    exit_with(learner)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    seed_everything(worker_seed(cfg, rank, generation))
    env = make_worker_env(cfg, rank, generation)
    local = ActorCritic(env, cfg.hidden)
    global_params = list(global_model.parameters())
    optimizer = shared_optimizer(global_params, cfg, optimizer_state)
    estimator = NStepEstimator(gamma=cfg.gamma, critic=local.critic)
    loss = make_loss(local, cfg)
    collector = local_collector(
        env, fast_policy(local.actor), frames_per_batch=env.batch_size[0] * cfg.t_max
    )
    batches = iter(collector)
    while not stop.is_set():
        local.load_state_dict(global_model.state_dict())
        batch = next(batches)
        update(local, batch, cfg, estimator, loss)
        for global_param, local_param in zip(global_params, local.parameters(), strict=True):
            global_param.grad = local_param.grad
        set_lr(optimizer, cfg, shared.frames(), bool(shared.goal_reached))
        optimizer.step()
        shared.counts[rank, 1] += 1
        shared.counts[rank, 0] += batch.numel()
        returns = finished_returns(batch)
        if returns:
            shared.returns[rank] = sum(returns) / len(returns)
    collector.shutdown()


# ---- the run -----------------------------------------------------------------------------------


def main(cfg: Options) -> dict[str, Any]:
    """Train A3C; return the summary (also written to summary.json in the run directory)."""
    check(cfg)
    prepare(cfg)
    eval_env = envs.make_env(
        cfg.env, num_envs=cfg.eval_episodes, seed=cfg.seed + 10**6, **env_kwargs(cfg)
    )
    model = ActorCritic(eval_env, cfg.hidden, cfg.init)
    params = list(model.parameters())
    optimizer: torch.optim.Optimizer | SharedOptimizerState
    if cfg.mode == "hogwild":
        model.share_memory()
        optimizer = SharedOptimizerState(params, cfg.optimizer)
    else:
        optimizer = shared_optimizer(params, cfg)
    trainer = Trainer(
        RECIPE,
        cfg,
        state={"model": model, "optimizer": optimizer},
        eval_policy=fast_policy(model.actor),
        eval_env=eval_env,
        tags={"mode": cfg.mode},
        counters={"worker_restarts": 0},
    )
    if trainer.remaining:
        with trainer:
            if isinstance(optimizer, SharedOptimizerState):
                _run_hogwild(cfg, model, optimizer, trainer)
            else:
                _run_collector(cfg, model, optimizer, trainer)
    return trainer.finish(
        mode=cfg.mode,
        workers=cfg.workers,
        action_repeat=action_repeat(cfg),
        worker_restarts=int(trainer.counters["worker_restarts"]),
    )


def _replaced_worker(trainer: Trainer, cfg: Options, died: str) -> None:
    """Count and log a dead worker's replacement, or raise ``WorkerDied`` once
    ``--max-restarts`` are used up."""
    restarts = int(trainer.counters["worker_restarts"])
    if restarts >= cfg.max_restarts:
        raise WorkerDied(f"{died}; {restarts} of --max-restarts {cfg.max_restarts} used")
    trainer.counters["worker_restarts"] = restarts + 1
    trainer.run.log(trainer.frames, {"train/worker_restarts": restarts + 1})
    print(f"{died}; replacing it ({restarts + 1} of --max-restarts {cfg.max_restarts})", flush=True)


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
            _replaced_worker(trainer, cfg, str(died))


def _collect(
    cfg: Options, model: ActorCritic, optimizer: torch.optim.Optimizer, trainer: Trainer
) -> None:
    """One collector's life: train on its batches until the budget is spent or a worker dies."""
    estimator = NStepEstimator(gamma=cfg.gamma, critic=model.critic)
    loss = make_loss(model, cfg)
    policy = VersionedPolicy(model)
    generation = int(trainer.counters["worker_restarts"])
    env_fns = [
        functools.partial(make_worker_env, cfg, rank, generation) for rank in range(cfg.workers)
    ]
    frames_per_batch = cfg.envs_per_worker * cfg.t_max
    remaining = whole_batches(trainer.remaining, frames_per_batch)
    on_ray = cfg.collector_backend == "ray"
    collector: Any
    if on_ray:
        collector = ray_collector(
            cfg,
            env_fns,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=remaining,
            sync=False,
        )
    else:
        collector = async_collector(
            env_fns, policy, frames_per_batch=frames_per_batch, total_frames=remaining
        )
    watchdog = None if on_ray else Watchdog(collector.procs)
    try:
        for batch in trainer.timed(collector, "wait"):
            with trainer.time("update"):
                versions = batch["policy_version"]
                out, grad_norm = update(model, batch, cfg, estimator, loss)
                set_lr(optimizer, cfg, trainer.frames, trainer.goal_frames is not None)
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
    except Exception as error:
        dead = watchdog.check() if watchdog is not None else ray_worker_death(error, collector)
        if dead:
            raise WorkerDied(dead) from error
        raise
    finally:
        if on_ray:
            collector.shutdown(timeout=10)
        else:
            assert watchdog is not None
            watchdog.stop()
            if watchdog.dead:
                watchdog.kill_survivors()
            collector.shutdown(timeout=10, raise_on_error=False)


def _run_hogwild(
    cfg: Options, model: ActorCritic, optimizer: SharedOptimizerState, trainer: Trainer
) -> None:
    """Run the hogwild workers until the budget is spent, restarting any that dies."""
    ctx = worker_context()
    shared = HogwildShared.create(cfg.workers, trainer.frames, trainer.goal_frames is not None)
    stop = ctx.Event()

    def spawn(rank: int) -> Any:
        generation = int(trainer.counters["worker_restarts"])
        process = ctx.Process(
            target=hogwild_worker,
            args=(rank, cfg, model, optimizer.tensors, shared, stop, os.getpid(), generation),
            daemon=True,
        )
        process.start()
        return process

    counted = torch.zeros(2, dtype=torch.int64)
    workers = [spawn(rank) for rank in range(cfg.workers)]

    def count() -> None:
        nonlocal counted
        now = shared.counts.sum(0)
        frames, updates = (int(x) for x in now - counted)
        counted = now
        returns = [r for r in shared.returns.tolist() if not math.isnan(r)]
        model.version.fill_(trainer.updates + updates)
        metrics = None
        if trainer.log_due:
            metrics = {
                "train/updates": float(trainer.updates + updates),
                "train/lr": scheduled_lr(cfg, shared.frames(), bool(shared.goal_reached)),
            }
        trainer.step(None, metrics, frames=frames, updates=updates, returns=returns)
        shared.goal_reached.fill_(trainer.goal_frames is not None)

    try:
        while trainer.remaining:
            multiprocessing.connection.wait([w.sentinel for w in workers], timeout=0.2)
            for rank, worker in enumerate(workers):
                if worker.exitcode is None:
                    continue
                died = f"hogwild worker {rank} died (exit code {worker.exitcode})"
                _replaced_worker(trainer, cfg, died)
                workers[rank] = spawn(rank)
            count()
    finally:
        stop.set()
        for worker in workers:
            worker.join(timeout=10)
            if worker.is_alive():
                worker.kill()
    count()


if __name__ == "__main__":
    cli(main, Options, description=__doc__)
