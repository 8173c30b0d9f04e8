"""The options every recipe shares, their checks and the per-env defaults.

``CommonOptions`` (budget, seed, device, logging, evaluation, checkpoints), ``EnvOptions`` (the
env's backend, discrete force levels, action repeat), ``MazeOptions`` and
``TabularControlOptions`` for the tabular recipes, ``WorkerOptions`` (worker processes and
their restarts) and the collector backends' (``CollectorOptions``), each with a ``check()``
that refuses a bad value before any work, naming the option; ``ENV_DEFAULTS`` tables applied
by ``with_env_defaults``. What they check an env id against is its record in
``envs.registry`` (``GOALS`` comes from there too): this module imports no torch, so a recipe
checks its options before its heavy imports. The envs the options describe are built by
``rlpipe.run_envs``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from envs.gl import RenderingUnavailable, require_backend
from envs.registry import CONTROL_STEPS, ENV_IDS, GOALS, MAZE_MAX_STEPS, env_record
from rlpipe.options import (
    FRACTION,
    NON_NEGATIVE,
    POSITIVE,
    UNIT,
    Checked,
    OptionError,
    check_layers,
    check_positive,
    flag,
    literal_values,
)

C = TypeVar("C", bound="CommonOptions")

__all__ = ["GOALS", "MAZE_MAX_STEPS"]


@dataclass
class CommonOptions(Checked):
    env: str = "cartpole-balance"
    """Environment id: maze, cartpole-balance, cartpole-balance_sparse, cartpole-swingup,
    cartpole-swingup_sparse or CartPole-v1."""
    total_frames: int | None = None
    """Environment steps to train for, all workers together (default: the recipe's budget for
    the env, listed in its --help)."""
    seed: int = 0
    """Seed of the run; workers and envs derive theirs from it."""
    device: str = "cpu"
    """Where the learner's networks live: cpu, cuda, cuda:1..."""
    log_dir: Path | None = None
    """Run directory (default: runs/<recipe>-<env>-<time>)."""
    eval_every: int = 50_000
    """Evaluate the deterministic policy every this many frames (and at the end)."""
    eval_every_far: int | None = None
    """Evaluate only every this many frames while the run is far from its env's goal: before
    the training episodes return --eval-near of it, and after an evaluation has reached it
    (default: --eval-every, always)."""
    eval_near: Annotated[float, UNIT] = 0.0
    """The fraction of the env's goal that the training episodes' mean return must reach
    before evaluations run every --eval-every frames (0: from the start)."""
    eval_episodes: int = 5
    """Episodes per evaluation, run as one batch of envs separate from training."""
    final_eval_episodes: int = 20
    """Episodes of the final evaluation of the policy the run ends with (more than the periodic
    ones, so the number a run reports is firm)."""
    logger: Literal["csv", "tensorboard", "wandb", "mlflow"] = "csv"
    """metrics.csv is always written (python -m rlpipe.plot reads it); tensorboard, wandb and
    mlflow also send every metric to TorchRL's logger of that name (pip install tensorboard,
    wandb or mlflow; TensorBoard and MLflow write under the run directory)."""
    no_progress: bool = False
    """Hide the progress bar (it is hidden anyway when stderr is not a terminal)."""
    resume: Path | None = None
    """Continue from this run directory (its checkpoint.pt) or checkpoint file (.pt), in its
    run directory unless --log-dir is given."""
    checkpoint_every: int = 200_000
    """Write a checkpoint every this many frames (also at the end and on Ctrl-C)."""
    log_every: int = 5_000
    """Log training metrics (train/, loss/, time/) every this many frames."""
    threads: int = 1
    """Torch CPU threads (1 is fastest for these small networks, and leaves the other cores to
    the envs and other processes)."""
    video_every: int | None = None
    """Record one episode of the deterministic policy every this many frames (at the first
    evaluation at or after each multiple, and at the end) into videos/eval-<frames>.gif in the
    run directory (default: no videos; a finished run plays with python -m rlpipe.play)."""

    def check(self) -> None:
        super().check()
        if self.env not in ENV_IDS:
            raise OptionError(f"--env must be one of {', '.join(ENV_IDS)}, got {self.env!r}")
        if self.total_frames is None:
            raise OptionError(
                f"--total-frames: the recipe's ENV_DEFAULTS give no budget for --env "
                f"{self.env}; give --total-frames N (or add one there)"
            )
        check_positive(
            self,
            "total_frames",
            "eval_every",
            "eval_episodes",
            "final_eval_episodes",
            "checkpoint_every",
            "log_every",
            "threads",
        )
        if self.eval_every_far is not None:
            check_positive(self, "eval_every_far")
        if self.video_every is not None:
            check_positive(self, "video_every")
            try:
                if self.env.startswith("cartpole-"):
                    require_backend()
            except RenderingUnavailable as error:
                raise OptionError(f"--video-every: {error}") from None
        if not DEVICE.fullmatch(self.device):
            raise OptionError(f"--device must be cpu, cuda or cuda:N, got {self.device!r}")
        if self.resume is not None and self.resume.is_dir():
            self.resume = self.resume / "checkpoint.pt"
            if not self.resume.is_file():
                raise OptionError(
                    f"--resume {str(self.resume.parent)!r}: the run directory holds no "
                    "checkpoint.pt yet (one is written every --checkpoint-every frames and at "
                    "the end)"
                )
        if self.resume is not None and not self.resume.is_file():
            raise OptionError(f"--resume {str(self.resume)!r}: no such file or run directory")
        if self.log_dir is not None and self.log_dir.exists() and not self.log_dir.is_dir():
            raise OptionError(
                f"--log-dir {str(self.log_dir)!r} is a file; name a directory (new or existing)"
            )
        if self.logger != "csv" and importlib.util.find_spec(self.logger) is None:
            raise OptionError(
                f"--logger {self.logger} needs the {self.logger} package: pip install {self.logger}"
            )


DEVICE = re.compile(r"cpu|cuda(:[0-9]+)?")
"""The ``--device`` values a recipe accepts (whether CUDA is there is checked once torch is
imported, ``rlpipe.harness.prepare``)."""

EnvDefaults = dict[str, dict[str, Any]]
"""A recipe's per-env defaults: option values keyed by env id, by ``"cartpole"`` for every
cart-pole task, or by ``"*"`` for every env (``{"*": {"total_frames": 400_000},
"cartpole-swingup_sparse": {...}}``)."""


class EnvDefaultsError(ValueError):
    """A recipe's ``ENV_DEFAULTS`` names what it may not: an error of the recipe, not of the
    command line."""


def with_env_defaults(cfg: C, defaults: EnvDefaults) -> C:
    """``cfg`` with every option left at None that ``defaults`` names for ``--env`` set: the
    env id's entry, then its family's (``"cartpole"``), then every env's (``"*"``), the most
    specific winning. The one way a recipe
    gives an option a per-env default; ``env_defaults_help`` lists them for ``--help``, and the
    values chosen are what ``config.json`` records. An entry may only name options whose
    default is None (one given on the command line, or any other, would be overridden or
    ignored without a word)."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for key, entry in defaults.items():
        for name in entry:
            if name not in fields or fields[name].default is not None:
                open_ = ", ".join(n for n, f in fields.items() if f.default is None)
                raise EnvDefaultsError(
                    f"ENV_DEFAULTS[{key!r}] names {name!r}, which is not an option of "
                    f"{type(cfg).__name__} whose default is None; it may name: {open_}"
                )
    family = env_family(cfg.env)
    merged = {**defaults.get("*", {}), **defaults.get(family, {}), **defaults.get(cfg.env, {})}
    unset = {name: value for name, value in merged.items() if getattr(cfg, name) is None}
    return dataclasses.replace(cfg, **unset) if unset else cfg


def env_defaults_help(defaults: EnvDefaults) -> str:
    """``defaults`` as ``--help`` lines: one per env id or family, option flags and values."""

    def shown(value: Any) -> str:
        return (
            f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else str(value)
        )

    lines = [
        f"  {_SHOWN_KEYS.get(key, key)}: "
        + ", ".join(f"--{name.replace('_', '-')} {shown(v)}" for name, v in entry.items())
        for key, entry in defaults.items()
    ]
    return "Defaults per env (an env id's entry over cartpole-*'s, both over every env's):\n" + (
        "\n".join(lines)
    )


_SHOWN_KEYS = {"cartpole": "cartpole-*", "*": "every env"}


@dataclass
class EnvOptions(CommonOptions):
    backend: Literal["mujoco", "dm_control", "numpy", "gymnasium"] | None = None
    """How the env is stepped. cartpole-*: mujoco (default: rlpipe's batched MuJoCo) or
    dm_control (TorchRL's DMControlEnv, same physics, far slower); CartPole-v1: numpy
    (default: gymnasium's equations batched) or gymnasium (TorchRL's GymEnv, slower; see
    benchmarks/results/throughput.md)."""
    discrete_actions: int | None = None
    """cartpole-* only: act with K evenly spaced force levels in [-1, 1] (default: 3 on the
    balance tasks, 5 on swing-up, which learn far faster here than a continuous force); 0: the
    continuous force."""
    action_repeat: int | None = None
    """cartpole-* only: apply each action for K of dm-control's 10 ms control steps, their
    rewards summed, so an episode is 1000 / K steps and its return stays in [0, 1000]; K must
    divide 1000 (default: the recipe's: 2 in a3c.py and a2c.py, 4 in a3c.py on
    cartpole-swingup_sparse and in ppo.py on cartpole-swingup and swingup_sparse, 1
    elsewhere)."""

    def check(self) -> None:
        super().check()
        family = env_family(self.env)
        if self.backend is not None:
            accepted = env_record(self.env).backends
            if not accepted:
                raise OptionError(
                    f"--backend applies to the cartpole-* envs and CartPole-v1, not {self.env!r}"
                )
            if self.backend not in accepted:
                raise OptionError(
                    f"--backend for {self.env} must be one of {', '.join(accepted)}, "
                    f"got {self.backend!r}"
                )
        if self.discrete_actions is not None:
            if family != "cartpole":
                raise OptionError(
                    f"--discrete-actions applies to the cartpole-* envs only, not {self.env!r}"
                )
            if self.discrete_actions == 1 or self.discrete_actions < 0:
                raise OptionError(
                    f"--discrete-actions must be 0 or >= 2, got {self.discrete_actions}"
                )
        if self.action_repeat is not None:
            if family != "cartpole":
                raise OptionError(
                    f"--action-repeat applies to the cartpole-* envs only, not {self.env!r}"
                )
            if self.action_repeat < 1 or CONTROL_STEPS % self.action_repeat:
                raise OptionError(
                    f"--action-repeat must divide the cart-pole's {CONTROL_STEPS}-step "
                    f"episode (1, 2, 4, 5, 8, 10...), got {self.action_repeat}"
                )


def env_family(env_id: str) -> str:
    """``cartpole`` for the four dm-control tasks, else the id itself (``envs.registry``)."""
    return env_record(env_id).family if env_id in ENV_IDS else env_id


@dataclass
class LearnerOptions(Checked):
    """The options of every recipe that trains a network: discount, learning rate, layers."""

    gamma: Annotated[float, UNIT] = 0.99
    """Discount factor in [0, 1]."""
    lr: Annotated[float, POSITIVE] = 1e-3
    """Learning rate."""
    eps: Annotated[float | None, POSITIVE] = None
    """The optimizer's epsilon, added to the root mean square it divides by (default: 1e-5 for
    rmsprop, as in A3C; 1e-8, torch's, for adam)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the networks."""

    def check(self) -> None:
        check_layers(self.hidden)
        super().check()


@dataclass
class ScheduleOptions(Checked):
    """The learning rate's schedule over a run (``rlpipe.schedules.LearningRate``)."""

    lr_schedule: Literal["constant", "linear", "cooldown"] | None = None
    """constant; linear: to 0 over the run (Mnih et al. 2016); cooldown: constant, then linearly
    to 0 over the last --lr-cooldown of the run, so the final policy keeps what it reached
    (default: the recipe's, per env, below)."""
    lr_cooldown: Annotated[float, FRACTION] = 0.25
    """With --lr-schedule cooldown: the fraction of the run, at its end, over which the learning
    rate decays to 0, in (0, 1]."""
    lr_drop_at: float | None = None
    """The evaluation return from which --lr-at-goal applies (default: the recipe's, per env,
    below; none: never)."""
    lr_at_goal: Annotated[float | None, FRACTION] = None
    """Once an evaluation has returned --lr-drop-at, the learning rate is this fraction of what
    the schedule gives, in (0, 1], so the policy keeps what it reached (default: the recipe's,
    below; none: 1)."""

    def check(self) -> None:
        if self.lr_drop_at is not None and self.lr_at_goal in (None, 1.0):
            raise OptionError(
                f"--lr-drop-at {self.lr_drop_at} changes nothing with --lr-at-goal "
                f"{self.lr_at_goal}: give --lr-at-goal below 1"
            )
        super().check()


@dataclass
class IntrinsicOptions(Checked):
    """An exploration bonus added to the advantage (``rlpipe.exploration``)."""

    intrinsic: Literal["none", "rnd"] = "none"
    """none, or rnd: random network distillation's novelty bonus (Burda et al. 2018), with its
    own critic and non-episodic returns, and the predictor's regression in the loss."""
    intrinsic_coef: Annotated[float, NON_NEGATIVE] = 0.5
    """Weight of the intrinsic advantage next to the extrinsic one (the paper's 1 to 2)."""
    intrinsic_gamma: Annotated[float, UNIT] = 0.99
    """Discount of the intrinsic returns."""
    rnd_coef: Annotated[float, NON_NEGATIVE] = 1.0
    """Weight of the predictor's regression in the loss."""


@dataclass
class ActorCriticOptions(LearnerOptions):
    """An actor and a critic trained on one loss: the weights of its terms, gradient clipping."""

    value_coef: Annotated[float, NON_NEGATIVE] = 0.5
    """Weight of the critic's squared error."""
    entropy_coef: Annotated[float, NON_NEGATIVE] = 0.0
    """Weight of the entropy bonus."""
    max_grad_norm: Annotated[float, POSITIVE] = 0.5
    """Clip each update's gradient to this global norm."""
    reward_scale: Annotated[float, POSITIVE] = 1.0
    """Multiply rewards by this before forming returns and advantages, so the critic fits
    smaller values; logged returns are unscaled."""
    init: Literal["default", "orthogonal"] = "default"
    """How the actor's and critic's weights start: default (PyTorch's) or orthogonal (gain
    sqrt(2), the policy's last layer 0.01 so it starts near uniform, the critic's 1; zero
    biases)."""


@dataclass
class MazeOptions(CommonOptions):
    env: str = "maze"
    """Environment id: only maze (tabular methods need a finite state space)."""
    slip: Annotated[float, UNIT] = 0.0
    """Probability of slipping to a perpendicular cell, in [0, 1]."""
    start: Literal["nonterminal", "uniform", "layout"] = "nonterminal"
    """Where episodes start: nonterminal (any non-terminal cell, so every cell gets visited),
    uniform (any cell) or layout (the S cells)."""
    gamma: Annotated[float, UNIT] = 0.9
    """Discount factor in [0, 1] (the exact solution uses the same)."""

    def check(self) -> None:
        super().check()
        if self.env != "maze":
            raise OptionError(
                f"--env {self.env}: a tabular method needs the maze's finite state space; use "
                "--env maze"
            )


@dataclass
class TabularControlOptions(MazeOptions):
    total_frames: int = 200_000
    """Environment steps to train for."""
    eval_every: int = 20_000
    """Evaluate the greedy policy (and compare Q with Q*) every this many frames."""
    num_envs: int = 16
    """Mazes stepped together."""
    alpha: Annotated[float, FRACTION] = 0.5
    """Initial step size in (0, 1]."""
    alpha_end: Annotated[float, FRACTION] = 0.05
    """Step size at the end of the run (linear decay), in (0, 1]."""
    eps_start: Annotated[float, UNIT] = 0.5
    """Initial exploration rate."""
    eps_end: Annotated[float, UNIT] = 0.1
    """Final exploration rate."""
    eps_frames: int = 100_000
    """Frames over which epsilon decays linearly."""

    def check(self) -> None:
        super().check()
        check_positive(self, "num_envs", "eps_frames")


@dataclass
class WorkerOptions(Checked):
    """A run whose workers are processes the learner starts, watches and replaces."""

    workers: int = field(default_factory=lambda: max(2, os.cpu_count() or 2))
    """Worker processes (default: one per CPU core, at least 2)."""
    max_restarts: int = 3
    """How many times dead workers are replaced (from the current weights) before the run
    stops with an error; logged as train/worker_restarts."""

    def check(self) -> None:
        check_positive(self, "workers")
        if self.max_restarts < 0:
            raise OptionError(f"--max-restarts must be >= 0, got {self.max_restarts}")
        super().check()


RAY_MISSING = '--collector-backend ray needs Ray: pip install -e ".[distributed]"'


def have_ray() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class CollectorBackendOptions(Checked):
    collector_backend: Literal["process", "ray"] = "process"
    """process: collect on this machine; ray: collector workers are Ray actors (TorchRL's Ray
    backend), on a local Ray instance or the cluster at --ray-address."""
    ray_address: str | None = None
    """Ray cluster to join: auto, or the head's host:port (default: start a local instance)."""
    ray_cpus_per_worker: Annotated[float, POSITIVE] = 1.0
    """CPUs Ray reserves for each collector actor."""

    def check(self) -> None:
        check_backend(self)
        super().check()


@dataclass
class RayWorkersOption:
    ray_workers: int = 2
    """Ray collector actors with --collector-backend ray; --num-envs is split among them."""


@dataclass
class CollectorOptions(CollectorBackendOptions, RayWorkersOption):
    """The backend options of a recipe whose one batch of envs the Ray actors split (a2c, ppo,
    dqn); ga3c's workers have batches of their own."""


_RAY_DEFAULTS = {
    field.name: field.default
    for options in (CollectorBackendOptions, RayWorkersOption)
    for field in dataclasses.fields(options)
    if field.name.startswith("ray_")
}
"""The ``--ray-*`` options' defaults: any other value is refused with the process backend."""


def check_backend(cfg: CollectorBackendOptions) -> None:
    """Fail on a bad backend option, or on ``ray`` without Ray installed. The backends a recipe
    accepts are its ``--collector-backend``'s ``Literal``; its Ray actors are ``--ray-workers``,
    or ``--workers`` where it has no such option (ga3c.py)."""
    backends = literal_values(typing.get_type_hints(type(cfg))["collector_backend"]) or ()
    actors = getattr(cfg, "ray_workers", None) or getattr(cfg, "workers", 1)
    if cfg.collector_backend not in backends:
        raise OptionError(
            f"--collector-backend must be {', '.join(backends[:-1])} or {backends[-1]}, "
            f"got {cfg.collector_backend!r}"
        )
    workers = getattr(cfg, "ray_workers", 1)
    if workers < 1:
        raise OptionError(f"--ray-workers must be >= 1, got {workers}")
    if cfg.collector_backend != "ray":
        for name, default in _RAY_DEFAULTS.items():
            value = getattr(cfg, name, default)
            if value != default:
                raise OptionError(f"{flag(name)} {value} applies to --collector-backend ray only")
        return
    device = getattr(cfg, "device", "cpu")
    if device != "cpu":
        raise OptionError(
            f"--device {device} with --collector-backend ray: the Ray workers and "
            "the weights they receive are on the CPU; run the learner with --device cpu"
        )
    num_envs = getattr(cfg, "num_envs", None)
    if num_envs is not None and num_envs % workers:
        raise OptionError(
            f"--num-envs {num_envs} must be a multiple of --ray-workers {workers}: each Ray "
            "worker steps the same number of envs"
        )
    cpus = os.cpu_count() or 1
    if cfg.ray_address is None and actors * cfg.ray_cpus_per_worker > cpus:
        raise OptionError(
            f"{actors} Ray workers x --ray-cpus-per-worker {cfg.ray_cpus_per_worker:g} need more "
            f"than the local instance's {cpus} CPUs, and would wait for them for ever; lower "
            "--ray-cpus-per-worker or the number of workers"
        )
    if not have_ray():
        raise OptionError(RAY_MISSING)
