"""A3C: asynchronous advantage actor-critic (Mnih et al. 2016, Algorithm S3).

Each worker collects t_max steps, forms n-step returns bootstrapped from the critic,

    R_t = r_t + gamma r_{t+1} + ... + gamma^(k-1) r_{t+k-1} + gamma^k (1 - terminated) V(s_{t+k}),

and the global actor-critic minimises the A2C composition
``PolicyGradient + value_coef * ValueLoss - entropy_coef * Entropy`` with A_t = R_t - V(s_t).
The learner scales rewards by ``--reward-scale`` before forming R_t; on the cart-pole tasks each
action holds for ``--action-repeat`` (default 2) control steps.

Two modes share the model, estimator and loss:
- ``collector`` (default): TorchRL's ``MultiAsyncCollector`` runs the workers; the learner
  consumes each batch as soon as any worker delivers it and steps. The workers act with the
  learner's parameters in shared memory, so each step reaches them at once (``--weight-sync
  push`` also waits for every worker's acknowledgement). With ``--collector-backend ray`` the
  workers are Ray actors (TorchRL's Ray collector, on this machine or a cluster) and each gets
  the weights by TorchRL's Ray weight sync before its next batch. Every batch carries the
  policy version it was collected with (``train/staleness``).
- ``hogwild``: the chapter's algorithm as written. Workers pull the global weights, collect with
  a TorchRL ``Collector``, compute gradients locally and step a shared optimizer (statistics and
  step count in shared memory) on the shared global network, without a lock.

    python recipes/a3c.py
    python recipes/a3c.py --mode hogwild --workers 2 --optimizer rmsprop
    python recipes/a3c.py --collector-backend ray --ray-address auto --workers 8
    python recipes/a3c.py --env CartPole-v1 --total-frames 300000
"""

from __future__ import annotations

import functools
import multiprocessing.connection
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import torch
import torch.multiprocessing as mp
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.collectors import Collector, MultiAsyncCollector

import envs
from rlpipe import losses
from rlpipe.distributed import (
    CollectorBackendOptions,
    WorkerDied,
    check_backend,
    is_ray_worker_death,
    ray_collector,
    worker_seed,
)
from rlpipe.estimators import NStepEstimator
from rlpipe.models import fast_policy, make_critic, make_policy
from rlpipe.options import OptionError, check_literals, check_range, cli
from rlpipe.run import (
    EnvOptions,
    Run,
    action_repeat,
    check_env_options,
    env_kwargs,
    episode_limit,
    evaluate,
    format_summary,
    load_checkpoint,
    parameter_shapes,
    prepare,
    raise_interrupt,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
    whole_batches,
)

RECIPE = "a3c"


@dataclass
class Options(EnvOptions, CollectorBackendOptions):
    default_action_repeat: ClassVar[int] = 2
    """On the cart-pole tasks each action holds for 2 control steps (20 ms): in sweeps here that
    halved the frames to eval >= 950 (its 10 ms steps make a 100-step horizon of gamma 0.99
    only 1 s of physics); 4 was too coarse to keep the cart centred."""

    total_frames: int = 300_000
    """Environment steps to train for, all workers together (with the action repeat, each is
    that many control steps of the simulator)."""
    eval_every: int = 25_000
    """Evaluate the global network's deterministic policy every this many frames."""
    mode: Literal["collector", "hogwild"] = "collector"
    """collector: TorchRL MultiAsyncCollector workers, one learner; hogwild: workers that each
    compute gradients and step a shared optimizer on shared weights."""
    workers: int = field(default_factory=lambda: max(2, os.cpu_count() or 2))
    """Worker processes (default: one per CPU core, at least 2)."""
    envs_per_worker: int = 8
    """Environments each worker steps as one batch."""
    t_max: int = 8
    """Steps per worker batch: the n of the n-step returns."""
    gamma: float = 0.99
    """Discount factor in [0, 1]."""
    reward_scale: float = 0.1
    """The learner multiplies rewards by this before forming returns, so the critic fits values
    of 10-20 instead of 100-200 (cart-pole: up to 1 per control step, 2 per step with the action
    repeat, discounted by gamma 0.99); logged returns are unscaled."""
    lr: float = 1.5e-3
    """Learning rate of the shared optimizer."""
    lr_schedule: Literal["constant", "linear"] = "constant"
    """constant, or linear: anneal the learning rate to 0 over --total-frames, as the paper
    does. Here linear reached eval 950 in 10 of 14 runs, each then ending at 988-991; constant
    in 21 of 22, sooner, but 5 of those ended below 950 (two below 300)."""
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    """rmsprop as in the paper (alpha 0.99, eps 1e-5), or adam."""
    value_coef: float = 0.5
    """Weight of the critic's squared error."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Clip each update's gradient to this global norm."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the actor and of the critic."""
    max_restarts: int = 3
    """How many times dead hogwild workers are restarted before the run stops."""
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
            "--collector-backend ray applies to --mode collector: hogwild workers share "
            "memory with the learner, so they run on this machine"
        )
    check_range("gamma", cfg.gamma, low=0.0, high=1.0)
    for name in ("lr", "max_grad_norm", "reward_scale"):
        check_range(name, getattr(cfg, name), low=0.0, low_open=True)
    for name in ("value_coef", "entropy_coef"):
        check_range(name, getattr(cfg, name), low=0.0)
    for name in ("workers", "envs_per_worker", "t_max"):
        if getattr(cfg, name) < 1:
            raise OptionError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if cfg.max_restarts < 0:
        raise OptionError(f"--max-restarts must be >= 0, got {cfg.max_restarts}")
    if not cfg.hidden or min(cfg.hidden) < 1:
        raise OptionError(f"--hidden must be positive layer sizes, got {cfg.hidden}")


# ---- environment and model ---------------------------------------------------------------------


def make_worker_env(cfg: Options, rank: int) -> Any:
    return envs.make_env(
        cfg.env, num_envs=cfg.envs_per_worker, seed=worker_seed(cfg, rank), **env_kwargs(cfg)
    )


class ActorCritic(nn.Module):
    """The global network: an actor, a critic, and the update count their weights come from."""

    version: torch.Tensor

    def __init__(self, env: Any, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.actor = make_policy(env, hidden=hidden)
        self.critic = make_critic(env, hidden=hidden)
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


def make_optimizer(
    params: list[nn.Parameter], cfg: Options, shared: list[dict[str, torch.Tensor]] | None = None
) -> torch.optim.Optimizer:
    """RMSProp (alpha 0.99, eps 1e-5, as in the paper) or Adam; ``shared`` state if given.

    With ``shared`` (from ``shared_optimizer_state``), every process that builds the optimizer
    on the shared parameters updates the same statistics and step count, in shared memory.
    """
    optimizer: torch.optim.Optimizer
    if cfg.optimizer == "rmsprop":
        optimizer = torch.optim.RMSprop(params, lr=cfg.lr, alpha=0.99, eps=1e-5, foreach=False)
    else:
        optimizer = torch.optim.Adam(params, lr=cfg.lr, foreach=False)
    if shared is not None:
        for param, state in zip(params, shared, strict=True):
            optimizer.state[param] = state
    return optimizer


def set_lr(optimizer: torch.optim.Optimizer, cfg: Options, frames: int) -> None:
    """The learning rate after ``frames`` frames: ``lr * (1 - frames / total_frames)`` when
    annealed linearly (Mnih et al. 2016), else ``lr``."""
    lr = cfg.lr
    if cfg.lr_schedule == "linear":
        lr *= max(0.0, 1.0 - frames / cfg.total_frames)
    for group in optimizer.param_groups:
        group["lr"] = lr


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
    batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg.reward_scale)
    estimator(batch)
    out = loss(batch)
    model.zero_grad(set_to_none=True)
    losses.total(out).backward()
    grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
    return out, grad_norm


def finished_returns(batch: TensorDictBase) -> list[float]:
    done = batch["next", "done"].squeeze(-1)
    return batch["next", "episode_reward"].squeeze(-1)[done].tolist()


# ---- hogwild workers ---------------------------------------------------------------------------


def hogwild_worker(
    rank: int,
    cfg: Options,
    global_model: ActorCritic,
    shared_state: list[dict[str, torch.Tensor]],
    frames: Any,
    updates: Any,
    stop: Any,
    reports: Any,
) -> None:
    """Pull global weights, collect t_max steps, push local gradients, step the shared optimizer."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    reports.cancel_join_thread()
    torch.set_num_threads(1)
    seed_everything(worker_seed(cfg, rank))
    env = make_worker_env(cfg, rank)
    local = ActorCritic(env, cfg.hidden)
    global_params = list(global_model.parameters())
    optimizer = make_optimizer(global_params, cfg, shared_state)
    estimator = NStepEstimator(gamma=cfg.gamma, critic=local.critic)
    loss = make_loss(local, cfg)
    collector = Collector(
        env,
        fast_policy(local.actor),
        frames_per_batch=env.batch_size[0] * cfg.t_max,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    while not stop.is_set():
        local.load_state_dict(global_model.state_dict())
        batch = next(batches)
        update(local, batch, cfg, estimator, loss)
        for global_param, local_param in zip(global_params, local.parameters(), strict=True):
            global_param.grad = local_param.grad
        set_lr(optimizer, cfg, frames.value)
        optimizer.step()
        with updates.get_lock():
            updates.value += 1
        with frames.get_lock():
            frames.value += batch.numel()
        reports.put(finished_returns(batch))
    collector.shutdown()


# ---- the run -----------------------------------------------------------------------------------


def main(cfg: Options) -> dict[str, Any]:
    """Train A3C; return the summary (also written to summary.json in the run directory)."""
    check(cfg)
    prepare(cfg)
    eval_env = envs.make_env(
        cfg.env, num_envs=cfg.eval_episodes, seed=cfg.seed + 10**6, **env_kwargs(cfg)
    )
    model = ActorCritic(eval_env, cfg.hidden)
    shapes = parameter_shapes(model)
    start = {"frames": 0, "updates": 0, "optimizer": None, "shared": None}
    if cfg.resume is not None:
        payload = load_checkpoint(cfg.resume, recipe=RECIPE, shapes=shapes)
        if payload["mode"] != cfg.mode:
            raise OptionError(f"--resume {cfg.resume}: a {payload['mode']} run, not {cfg.mode}")
        model.load_state_dict(payload["model"])
        set_rng_state(payload["rng"])
        start.update({k: payload[k] for k in ("frames", "updates", "optimizer", "shared")})
    run = Run(RECIPE, cfg, total=cfg.total_frames, start_frames=start["frames"])
    state: dict[str, Any] = {
        "frames": start["frames"],
        "updates": start["updates"],
        "eval": (float("nan"), float("nan")),
        "next_eval": (start["frames"] // cfg.eval_every + 1) * cfg.eval_every,
        "next_checkpoint": start["frames"] + cfg.checkpoint_every,
        "last_return": float("nan"),
    }
    interrupted = False
    error: str | None = None

    def do_eval() -> None:
        mean, std = evaluate(fast_policy(model.actor), eval_env, max_steps=episode_limit(cfg))
        state["eval"], state["eval_frames"] = (mean, std), state["frames"]
        run.log(
            state["frames"],
            {"eval/return_mean": mean, "eval/return_std": std, "time/wall_s": run.elapsed()},
        )
        if "time_to_950" not in state and mean >= 950:
            state["time_to_950"] = run.elapsed()

    def maybe_eval_and_checkpoint(save: Any) -> None:
        if state["frames"] >= state["next_eval"]:
            do_eval()
            state["next_eval"] += cfg.eval_every * max(
                1, (state["frames"] - state["next_eval"]) // cfg.eval_every + 1
            )
        if state["frames"] >= state["next_checkpoint"]:
            save()
            state["next_checkpoint"] += cfg.checkpoint_every

    signal_previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        train = _run_collector if cfg.mode == "collector" else _run_hogwild
        train(cfg, model, run, state, start, maybe_eval_and_checkpoint)
    except KeyboardInterrupt:
        interrupted = True
    except WorkerDied as died:
        error = str(died)
    finally:
        signal.signal(signal.SIGTERM, signal_previous)
    if "saver" in state:
        state["saver"]()
    if not interrupted and error is None and state.get("eval_frames") != state["frames"]:
        do_eval()
    summary = {
        "env": cfg.env,
        "mode": cfg.mode,
        "workers": cfg.workers,
        "action_repeat": action_repeat(cfg),
        "frames": state["frames"],
        "updates": state["updates"],
        "wall_time_s": run.elapsed(),
        "fps": state["frames"] / max(run.elapsed(), 1e-9),
        "eval_return_mean": state["eval"][0],
        "eval_return_std": state["eval"][1],
        "time_to_eval_950_s": state.get("time_to_950"),
        "interrupted": interrupted,
        "error": error,
        "restarts": state.get("restarts", 0),
    }
    summary = run.finish(summary)
    print(_format_summary(summary))
    if error is not None:
        raise SystemExit(f"error: {error}")
    return summary


def _format_summary(summary: dict[str, Any]) -> str:
    keys = (
        "algorithm",
        "mode",
        "env",
        "workers",
        "action_repeat",
        "frames",
        "updates",
        "wall_time_s",
        "fps",
        "eval_return_mean",
        "eval_return_std",
        "time_to_eval_950_s",
        "log_dir",
    )
    return format_summary({key: summary[key] for key in keys})


def _run_collector(
    cfg: Options,
    model: ActorCritic,
    run: Run,
    state: dict[str, Any],
    start: dict[str, Any],
    periodic: Any,
) -> None:
    optimizer = make_optimizer(list(model.parameters()), cfg)
    if start["optimizer"] is not None:
        optimizer.load_state_dict(start["optimizer"])
    estimator = NStepEstimator(gamma=cfg.gamma, critic=model.critic)
    loss = make_loss(model, cfg)
    policy = VersionedPolicy(model)
    env_fns = [functools.partial(make_worker_env, cfg, rank) for rank in range(cfg.workers)]
    frames_per_batch = cfg.envs_per_worker * cfg.t_max
    remaining = whole_batches(cfg.total_frames - state["frames"], frames_per_batch)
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
        collector = MultiAsyncCollector(
            env_fns,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=remaining,
            auto_register_policy_transforms=False,
        )

    def save() -> None:
        save_checkpoint(
            run.checkpoint_path,
            {
                "recipe": RECIPE,
                "mode": cfg.mode,
                "shapes": parameter_shapes(model),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "shared": None,
                "frames": state["frames"],
                "updates": state["updates"],
                "rng": rng_state(),
            },
        )

    state["saver"] = save
    timer = {"update": 0.0, "wait": 0.0}
    watchdog = None if on_ray else _Watchdog(collector.procs)
    tick = time.perf_counter()
    try:
        for batch in collector:
            timer["wait"] += time.perf_counter() - tick
            tick = time.perf_counter()
            staleness = (state["updates"] - batch["policy_version"].double()).mean().item()
            out, grad_norm = update(model, batch, cfg, estimator, loss)
            set_lr(optimizer, cfg, state["frames"])
            optimizer.step()
            state["updates"] += 1
            model.version.fill_(state["updates"])
            if cfg.weight_sync == "push" and not on_ray:
                collector.update_policy_weights_()
            state["frames"] += batch.numel()
            timer["update"] += time.perf_counter() - tick
            returns = finished_returns(batch)
            if returns:
                state["last_return"] = sum(returns) / len(returns)
            if state["frames"] >= state.setdefault("next_log", 0):
                state["next_log"] = (state["frames"] // cfg.log_every + 1) * cfg.log_every
                run.log(
                    state["frames"],
                    {
                        "train/episode_return": state["last_return"],
                        "train/staleness": staleness,
                        "train/batch_policy_version": batch["policy_version"]
                        .double()
                        .mean()
                        .item(),
                        "loss/policy": out["loss_policy"].item(),
                        "loss/value": out["loss_value"].item(),
                        "loss/entropy": out["loss_entropy"].item(),
                        "train/entropy": out["entropy"].item(),
                        "train/grad_norm": float(grad_norm),
                        "train/lr": optimizer.param_groups[0]["lr"],
                        "time/update_s": timer["update"],
                        "time/wait_s": timer["wait"],
                        "time/fps": state["frames"] / run.elapsed(),
                    },
                )
            run.progress(
                state["frames"],
                ret=state["last_return"],
                eval=state["eval"][0],
                updates=state["updates"],
                stale=staleness,
            )
            periodic(save)
            tick = time.perf_counter()
    except Exception as error:
        if is_ray_worker_death(error):
            raise WorkerDied(f"a Ray collector worker died: {error}") from error
        if isinstance(error, RuntimeError) and (
            "worker" in str(error) or "exit code" in str(error)
        ):
            raise WorkerDied(f"a collector worker died: {error}") from error
        raise
    finally:
        if on_ray:
            collector.shutdown(timeout=10)
        else:
            assert watchdog is not None
            watchdog.stop()
            if watchdog.dead:
                for process in collector.procs:
                    if _alive(process):
                        process.kill()
            collector.shutdown(timeout=10, raise_on_error=False)


def _alive(process: Any) -> bool:
    """``process.is_alive()``, False for a process object TorchRL has already closed."""
    try:
        return bool(process.is_alive())
    except ValueError:
        return False


class _Watchdog:
    """Interrupts the main thread with ``WorkerDied`` when a collector worker process ends.

    TorchRL 0.14.1's weight push waits for every worker's acknowledgement without a timeout,
    so a dead worker would hang the learner; a signal to the main thread breaks that wait.
    """

    def __init__(self, processes: list[Any]) -> None:
        self.processes, self.dead = processes, ""
        self._stopping = threading.Event()
        self._main = threading.main_thread().ident
        self._previous = signal.signal(signal.SIGUSR1, self._raise)
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _raise(self, signum: int, frame: object) -> None:
        raise WorkerDied(self.dead or "a collector worker died")

    def _watch(self) -> None:
        while not self._stopping.wait(0.5):
            for index, process in enumerate(self.processes):
                if not _alive(process):
                    self.dead = f"collector worker {index} died (exit code {process.exitcode})"
                    assert self._main is not None
                    signal.pthread_kill(self._main, signal.SIGUSR1)
                    return

    def stop(self) -> None:
        self._stopping.set()
        self._thread.join()
        signal.signal(signal.SIGUSR1, self._previous)


def _run_hogwild(
    cfg: Options,
    model: ActorCritic,
    run: Run,
    state: dict[str, Any],
    start: dict[str, Any],
    periodic: Any,
) -> None:
    model.share_memory()
    params = list(model.parameters())
    shared = shared_optimizer_state(params, cfg.optimizer)
    if start["shared"] is not None:
        for target, saved in zip(shared, start["shared"], strict=True):
            for key, value in saved.items():
                target[key].copy_(value)
    ctx = mp.get_context("spawn")
    frames = ctx.Value("q", state["frames"])
    updates = ctx.Value("q", state["updates"])
    stop = ctx.Event()
    reports = ctx.Queue()

    def spawn(rank: int) -> Any:
        process = ctx.Process(
            target=hogwild_worker,
            args=(rank, cfg, model, shared, frames, updates, stop, reports),
            daemon=True,
        )
        process.start()
        return process

    def save() -> None:
        save_checkpoint(
            run.checkpoint_path,
            {
                "recipe": RECIPE,
                "mode": cfg.mode,
                "shapes": parameter_shapes(model),
                "model": model.state_dict(),
                "optimizer": None,
                "shared": [{k: v.clone() for k, v in s.items()} for s in shared],
                "frames": state["frames"],
                "updates": state["updates"],
                "rng": rng_state(),
            },
        )

    state["saver"] = save
    state["restarts"] = 0
    workers = [spawn(rank) for rank in range(cfg.workers)]
    try:
        while state["frames"] < cfg.total_frames:
            multiprocessing.connection.wait([w.sentinel for w in workers], timeout=0.2)
            for rank, worker in enumerate(workers):
                if worker.exitcode is None:
                    continue
                state["restarts"] += 1
                run.log(state["frames"], {"train/worker_restarts": state["restarts"]})
                if state["restarts"] > cfg.max_restarts:
                    raise WorkerDied(
                        f"hogwild worker {rank} died (exit code {worker.exitcode}); "
                        f"{cfg.max_restarts} restarts used up"
                    )
                print(
                    f"worker {rank} died (exit code {worker.exitcode}); restarting it", flush=True
                )
                workers[rank] = spawn(rank)
            while True:
                try:
                    returns = reports.get_nowait()
                except queue.Empty:
                    break
                if returns:
                    state["last_return"] = sum(returns) / len(returns)
            state["frames"], state["updates"] = frames.value, updates.value
            model.version.fill_(state["updates"])
            if state["frames"] >= state.setdefault("next_log", 0):
                state["next_log"] = (state["frames"] // cfg.log_every + 1) * cfg.log_every
                run.log(
                    state["frames"],
                    {
                        "train/episode_return": state["last_return"],
                        "train/updates": state["updates"],
                        "time/fps": state["frames"] / run.elapsed(),
                    },
                )
            run.progress(
                state["frames"],
                ret=state["last_return"],
                eval=state["eval"][0],
                updates=state["updates"],
            )
            periodic(save)
    finally:
        stop.set()
        for worker in workers:
            worker.join(timeout=10)
            if worker.is_alive():
                worker.kill()
        state["frames"], state["updates"] = frames.value, updates.value


if __name__ == "__main__":
    cli(main, Options, description=__doc__)
