"""Run machinery shared by the learning recipes: common options, logs, progress, evaluation,
checkpoints and the summary.

A run directory holds ``config.json`` (the options), ``metrics.csv`` (long format: one row per
``frames, wall_time_s, key, value``, readable by ``python -m rlpipe.plot``; or TensorBoard event
files with ``--logger tensorboard``), ``checkpoint.pt`` (the last state), ``best.pt`` (the state
of the best evaluation) and ``summary.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import signal
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Literal, Protocol, TypeVar

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule
from tqdm import tqdm

import envs
from rlpipe import losses
from rlpipe.models import make_q_table
from rlpipe.options import OptionError, RunError, check_range, flag
from rlpipe.tabular import pair_weights, value_iteration

T = TypeVar("T")
C = TypeVar("C", bound="CommonOptions")

MAZE_MAX_STEPS = 100
"""Recipes truncate maze episodes here: a poor policy could otherwise wander for ever."""

GOALS: dict[str, float] = {
    "cartpole-balance": 950.0,
    "cartpole-balance_sparse": 950.0,
    "cartpole-swingup": 850.0,
    "cartpole-swingup_sparse": 850.0,
    "CartPole-v1": 475.0,
}
"""Evaluation return a run counts as having reached its goal at (``time_to_goal_s``)."""


@dataclass
class CommonOptions:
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
    eval_episodes: int = 5
    """Episodes per evaluation, run as one batch of envs separate from training."""
    final_eval_episodes: int = 20
    """Episodes of the final evaluation of the policy the run ends with (more than the periodic
    ones, so the number a run reports is firm)."""
    logger: Literal["csv", "tensorboard"] = "csv"
    """Where metrics go: metrics.csv, or TensorBoard event files (pip install tensorboard)."""
    no_progress: bool = False
    """Hide the progress bar (it is hidden anyway when stderr is not a terminal)."""
    resume: Path | None = None
    """Continue from this checkpoint (.pt), in its run directory unless --log-dir is given."""
    checkpoint_every: int = 200_000
    """Write a checkpoint every this many frames (also at the end and on Ctrl-C)."""
    log_every: int = 5_000
    """Log training metrics (train/, loss/, time/) every this many frames."""
    threads: int = 1
    """Torch CPU threads (1 is fastest for these small networks, and leaves the other cores to
    the envs and other processes)."""


def with_budget(cfg: C, budgets: dict[str, int]) -> C:
    """``cfg`` with ``total_frames`` set from ``budgets`` (keyed by env id, or ``"cartpole"``
    for every cart-pole task) when it was left at None."""
    if cfg.total_frames is not None or cfg.env not in envs.ENV_IDS:
        return cfg
    key = cfg.env if cfg.env in budgets else _family(cfg.env)
    return dataclasses.replace(cfg, total_frames=budgets[key])


def budget_help(budgets: dict[str, int]) -> str:
    return ", ".join(f"{env} {frames:,}" for env, frames in budgets.items())


def check_common(cfg: CommonOptions) -> None:
    """Validate the common options before any work; each error names its option."""
    if cfg.env not in envs.ENV_IDS:
        raise OptionError(f"--env must be one of {', '.join(envs.ENV_IDS)}, got {cfg.env!r}")
    names = (
        "total_frames",
        "eval_every",
        "eval_episodes",
        "final_eval_episodes",
        "checkpoint_every",
        "log_every",
    )
    for name in (*names, "threads"):
        value = getattr(cfg, name)
        if not isinstance(value, int) or value < 1:
            raise OptionError(f"--{name.replace('_', '-')} must be an int >= 1, got {value!r}")
    try:
        device = torch.device(cfg.device)
    except RuntimeError:
        raise OptionError(f"--device must be cpu, cuda or cuda:N, got {cfg.device!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise OptionError(f"--device {cfg.device}: CUDA is not available on this machine")
    if cfg.resume is not None and not cfg.resume.is_file():
        raise OptionError(f"--resume {str(cfg.resume)!r}: no such file")
    if cfg.logger == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise OptionError(
                "--logger tensorboard needs the tensorboard package: pip install tensorboard"
            ) from None


@dataclass
class EnvOptions(CommonOptions):
    backend: Literal["mujoco", "dm_control", "numpy", "gymnasium"] | None = None
    """How the env is stepped. cartpole-*: mujoco (default: rlpipe's batched MuJoCo) or
    dm_control (TorchRL's DMControlEnv, same physics, 20-30x slower); CartPole-v1: numpy
    (default: gymnasium's equations batched) or gymnasium (TorchRL's GymEnv, ~5x slower)."""
    discrete_actions: int | None = None
    """cartpole-* only: act with K evenly spaced force levels in [-1, 1] (default: 3 on the
    balance tasks, 5 on swing-up, which learn far faster here than a continuous force); 0: the
    continuous force."""
    action_repeat: int | None = None
    """cartpole-* only: apply each action for K of dm-control's 10 ms control steps, their
    rewards summed, so an episode is 1000 / K steps and its return stays in [0, 1000]; K must
    divide 1000 (default: the recipe's, 1 except in a3c.py)."""

    default_action_repeat: ClassVar[int] = 1
    """What ``action_repeat=None`` means on the cart-pole tasks; a recipe may raise it."""


_BACKENDS = {"cartpole": ("mujoco", "dm_control"), "CartPole-v1": ("numpy", "gymnasium")}


def _family(env_id: str) -> str:
    return "cartpole" if env_id.startswith("cartpole-") else env_id


def check_env_options(cfg: EnvOptions) -> None:
    """``check_common`` plus ``--backend`` and ``--discrete-actions`` against the chosen env."""
    check_common(cfg)
    family = _family(cfg.env)
    if cfg.backend is not None:
        accepted = _BACKENDS.get(family)
        if accepted is None:
            raise OptionError(
                f"--backend applies to the cartpole-* envs and CartPole-v1, not {cfg.env!r}"
            )
        if cfg.backend not in accepted:
            raise OptionError(
                f"--backend for {cfg.env} must be one of {', '.join(accepted)}, got {cfg.backend!r}"
            )
    if cfg.discrete_actions is not None:
        if family != "cartpole":
            raise OptionError(
                f"--discrete-actions applies to the cartpole-* envs only, not {cfg.env!r}"
            )
        if cfg.discrete_actions == 1 or cfg.discrete_actions < 0:
            raise OptionError(f"--discrete-actions must be 0 or >= 2, got {cfg.discrete_actions}")
    if cfg.action_repeat is not None:
        if family != "cartpole":
            raise OptionError(
                f"--action-repeat applies to the cartpole-* envs only, not {cfg.env!r}"
            )
        if cfg.action_repeat < 1 or envs.CONTROL_STEPS % cfg.action_repeat:
            raise OptionError(
                f"--action-repeat must divide the cart-pole's {envs.CONTROL_STEPS}-step "
                f"episode (1, 2, 4, 5, 8, 10...), got {cfg.action_repeat}"
            )


def action_repeat(cfg: EnvOptions) -> int:
    """Control steps per agent step: ``--action-repeat``, else the recipe's default on the
    cart-pole tasks, else 1."""
    if cfg.action_repeat is not None:
        return cfg.action_repeat
    return cfg.default_action_repeat if _family(cfg.env) == "cartpole" else 1


def env_kwargs(cfg: EnvOptions) -> dict[str, Any]:
    """The ``envs.make_env`` options these recipe options ask for."""
    if cfg.env == "maze":
        return {"max_steps": MAZE_MAX_STEPS}
    kwargs: dict[str, Any] = {} if cfg.backend is None else {"backend": cfg.backend}
    if _family(cfg.env) == "cartpole":
        levels = cfg.discrete_actions
        if levels is None:
            levels = 5 if "swingup" in cfg.env else 3
        if levels:
            kwargs["discrete_actions"] = levels
        repeat = action_repeat(cfg)
        if repeat != 1:
            kwargs["action_repeat"] = repeat
    return kwargs


def episode_limit(cfg: CommonOptions) -> int:
    """The most steps an episode lasts in a recipe: 1000 control steps on the cart-pole tasks
    (divided by the action repeat), 500 on CartPole-v1, or the maze's limit."""
    if _family(cfg.env) == "cartpole":
        repeat = action_repeat(cfg) if isinstance(cfg, EnvOptions) else 1
        return envs.CONTROL_STEPS // repeat
    return 500 if cfg.env == "CartPole-v1" else MAZE_MAX_STEPS


def whole_batches(frames: int, batch: int) -> int:
    """``frames`` rounded up to whole batches (what a collector delivers)."""
    return -(-frames // batch) * batch


@dataclass
class MazeOptions(CommonOptions):
    env: str = "maze"
    """Environment id: only maze (tabular methods need a finite state space)."""
    slip: float = 0.0
    """Probability of slipping to a perpendicular cell, in [0, 1]."""
    start: str = "nonterminal"
    """Where episodes start: nonterminal (any non-terminal cell, so every cell gets visited),
    uniform (any cell) or layout (the S cells)."""
    gamma: float = 0.9
    """Discount factor in [0, 1] (the exact solution uses the same)."""


def check_maze_options(cfg: MazeOptions, recipe: str) -> None:
    check_common(cfg)
    if cfg.env != "maze":
        raise OptionError(
            f"--env {cfg.env}: tabular {recipe} needs the maze's finite state space; use --env maze"
        )
    if cfg.start not in ("nonterminal", "uniform", "layout"):
        raise OptionError(f"--start must be one of nonterminal, uniform, layout, got {cfg.start!r}")
    for name in ("slip", "gamma"):
        value = getattr(cfg, name)
        if not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
            raise OptionError(f"{flag(name)} must be in [0, 1], got {value!r}")


@dataclass
class TabularControlOptions(MazeOptions):
    total_frames: int = 200_000
    """Environment steps to train for."""
    eval_every: int = 20_000
    """Evaluate the greedy policy (and compare Q with Q*) every this many frames."""
    num_envs: int = 16
    """Mazes stepped together."""
    alpha: float = 0.5
    """Initial step size in (0, 1]."""
    alpha_end: float = 0.05
    """Step size at the end of the run (linear decay), in (0, 1]."""
    eps_start: float = 0.5
    """Initial exploration rate."""
    eps_end: float = 0.1
    """Final exploration rate."""
    eps_frames: int = 100_000
    """Frames over which epsilon decays linearly."""


def check_tabular_control(cfg: TabularControlOptions, recipe: str) -> None:
    check_maze_options(cfg, recipe)
    check_positive(cfg, "num_envs", "eps_frames")
    for name in ("alpha", "alpha_end"):
        check_range(name, getattr(cfg, name), low=0.0, high=1.0, low_open=True)
    for name in ("eps_start", "eps_end"):
        check_range(name, getattr(cfg, name), low=0.0, high=1.0)


@dataclass
class TabularControl:
    """What tabular Q-learning and SARSA start from: training and evaluation mazes, the exact
    model and its Q*, a zero Q-table and the epsilon-greedy exploration module."""

    env: EnvBase
    eval_env: EnvBase
    model: Any
    star: Any
    qnet: Any
    exploration: Any


def tabular_control(cfg: TabularControlOptions) -> TabularControl:
    env = make_maze(cfg, cfg.num_envs, cfg.seed)
    model = env.base_env.model
    return TabularControl(
        env=env,
        eval_env=make_maze(cfg, cfg.eval_episodes, cfg.seed + 10**6),
        model=model,
        star=value_iteration(model.P, model.R, model.terminal, gamma=cfg.gamma),
        qnet=make_q_table(env),
        exploration=EGreedyModule(
            env.action_spec,
            eps_init=cfg.eps_start,
            eps_end=cfg.eps_end,
            annealing_num_steps=cfg.eps_frames,
        ),
    )


def tabular_update(
    cfg: TabularControlOptions,
    batch: TensorDictBase,
    loss: Any,
    optimizer: torch.optim.Optimizer,
    exploration: EGreedyModule,
    frames: int,
) -> dict[str, float]:
    """One tabular TD step on a flat batch of transitions: repeated (cell, action) pairs
    averaged, alpha decayed linearly by ``frames``, then epsilon annealed; the step's metrics."""
    cells = batch.get("observation").argmax(-1)
    batch.set("_weight", pair_weights(torch.stack([cells, batch.get("action")], -1)))
    alpha = linear(cfg.alpha, cfg.alpha_end, frames / cfg.total_frames)
    optimizer.param_groups[0]["lr"] = alpha
    with torch.enable_grad():
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        losses.total(out).backward()
    optimizer.step()
    exploration.step(batch.numel())
    return {**losses.metrics(out), "train/alpha": alpha, "train/epsilon": exploration.eps.item()}


def make_maze(
    cfg: MazeOptions, num_envs: int, seed: int, max_steps: int = MAZE_MAX_STEPS
) -> EnvBase:
    """Mazes as the options describe them, truncated at ``max_steps``."""
    return envs.make_env(
        "maze",
        num_envs=num_envs,
        seed=seed,
        max_steps=max_steps,
        slip=cfg.slip,
        start=cfg.start,
    )


def linear(start: float, end: float, fraction: float) -> float:
    """``start`` moved linearly to ``end`` as ``fraction`` goes from 0 to 1 (clamped)."""
    return start + (end - start) * min(max(fraction, 0.0), 1.0)


def check_positive(cfg: Any, *names: str) -> None:
    """Fail unless each named int option of ``cfg`` is >= 1."""
    for name in names:
        value = getattr(cfg, name)
        if not isinstance(value, int) or value < 1:
            raise OptionError(f"{flag(name)} must be an int >= 1, got {value!r}")


def prepare(cfg: CommonOptions) -> None:
    """Set torch's thread count and seed every RNG, before anything is built."""
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Python, NumPy and torch RNG states in a form ``torch.load(weights_only=True)`` accepts."""
    kind, keys, position, has_gauss, cached = np.random.get_state(legacy=True)
    return {
        "python": random.getstate(),
        "numpy": [kind, torch.from_numpy(np.array(keys)), position, has_gauss, cached],
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    kind, keys, *rest = state["numpy"]
    np.random.set_state((kind, keys.numpy(), *rest))
    torch.set_rng_state(state["torch"])


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` atomically: to a temporary file, then rename over ``path``, so a write
    that fails part-way leaves the previous file as it was."""
    tmp = path.with_suffix(".pt.tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(path: Path, *, recipe: str, shapes: dict[str, Any]) -> dict[str, Any]:
    """Load a checkpoint written by ``recipe`` for networks of these parameter ``shapes``."""
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:
        raise OptionError(
            f"--resume {path}: not a readable checkpoint (truncated, or not written by rlpipe)"
        ) from None
    if not isinstance(payload, dict) or "recipe" not in payload:
        raise OptionError(f"--resume {path}: not an rlpipe checkpoint")
    if payload["recipe"] != recipe:
        raise OptionError(
            f"--resume {path}: written by recipe {payload['recipe']!r}, not {recipe!r}"
        )
    if payload.get("shapes") != shapes:
        raise OptionError(
            f"--resume {path}: its networks do not match these options (checkpoint "
            f"{payload.get('shapes')}, options {shapes})"
        )
    return payload


def parameter_shapes(module: torch.nn.Module) -> dict[str, list[int]]:
    return {name: list(p.shape) for name, p in module.state_dict().items()}


def evaluate(
    policy: TensorDictModuleBase, env: EnvBase, *, max_steps: int, episodes: int | None = None
) -> tuple[float, float]:
    """Mean and standard deviation of the deterministic policy's episode returns.

    ``env`` holds a batch of envs, and each rollout counts each env's first episode; rollouts
    are repeated until ``episodes`` returns are in (default: one rollout, one episode per env).
    Episodes still running after ``max_steps`` count with their return so far.
    """
    wanted = env.batch_size.numel() if episodes is None else episodes
    found: list[torch.Tensor] = []
    while sum(len(e) for e in found) < wanted:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(
                max_steps, policy, break_when_any_done=False, auto_cast_to_device=True
            )
        done = rollout["next", "done"].squeeze(-1)
        returns = rollout["next", "episode_reward"].squeeze(-1)
        first = torch.where(done.any(-1), done.float().argmax(-1), done.shape[-1] - 1)
        found.append(returns.gather(-1, first.unsqueeze(-1)).reshape(-1).double().cpu())
    episode = torch.cat(found)[:wanted]
    std = episode.std(unbiased=False).item() if episode.numel() > 1 else 0.0
    return episode.mean().item(), std


class Run:
    """One run's directory, logger, progress bar and summary.

    ``log(frames, metrics)`` writes namespaced metrics (``train/``, ``eval/``, ``loss/``,
    ``time/``); ``finish(summary)`` writes ``summary.json`` and returns it.
    """

    def __init__(
        self,
        recipe: str,
        cfg: CommonOptions,
        *,
        total: int,
        start_frames: int = 0,
        start_wall_s: float = 0.0,
    ):
        if cfg.log_dir is not None:
            self.dir = cfg.log_dir
        elif cfg.resume is not None:
            self.dir = cfg.resume.parent
        else:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.dir = Path("runs") / f"{recipe}-{cfg.env}-{stamp}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.recipe = recipe
        self.checkpoint_path = self.dir / "checkpoint.pt"
        config = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()}
        (self.dir / "config.json").write_text(json.dumps({"recipe": recipe, **config}, indent=2))
        self.start = time.perf_counter() - start_wall_s
        self._csv_file = None
        self._writer: Any = None
        if cfg.logger == "csv":
            path = self.dir / "metrics.csv"
            fresh = not path.exists() or cfg.resume is None
            self._csv_file = path.open("w" if fresh else "a", newline="")
            self._csv = csv.writer(self._csv_file)
            if fresh:
                self._csv.writerow(["frames", "wall_time_s", "key", "value"])
        else:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.dir))
        show = not cfg.no_progress and sys.stderr.isatty()
        self.bar = tqdm(
            total=total, initial=start_frames, unit="frames", disable=not show, dynamic_ncols=True
        )
        self.latest: dict[str, float] = {}

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def log(self, frames: int, metrics: dict[str, float]) -> None:
        wall = self.elapsed()
        for key, value in metrics.items():
            value = float(value)
            self.latest[key] = value
            if self._csv_file is not None:
                self._csv.writerow([frames, f"{wall:.3f}", key, repr(value)])
            else:
                self._writer.add_scalar(key, value, frames)
        if self._csv_file is not None:
            self._csv_file.flush()

    def progress(self, frames: int, **postfix: float) -> None:
        self.bar.update(frames - self.bar.n)
        shown = {k: f"{v:.4g}" for k, v in postfix.items() if not math.isnan(v)}
        self.bar.set_postfix(shown, refresh=False)

    def finish(self, summary: dict[str, Any]) -> dict[str, Any]:
        self.bar.close()
        summary = {"algorithm": self.recipe, **summary, "log_dir": str(self.dir)}
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))
        if self._csv_file is not None:
            self._csv_file.close()
        if self._writer is not None:
            self._writer.close()
        return summary


def make_envs(cfg: EnvOptions, num_envs: int) -> tuple[EnvBase, EnvBase]:
    """The training envs (``num_envs``, seeded by ``--seed``) and the evaluation envs (one per
    ``--eval-episodes``, seeded apart)."""
    train = envs.make_env(cfg.env, num_envs=num_envs, seed=cfg.seed, **env_kwargs(cfg))
    return train, make_eval_env(cfg, cfg.eval_episodes)


def make_eval_env(cfg: CommonOptions, num_envs: int) -> EnvBase:
    """``num_envs`` evaluation envs of the kind the options describe, seeded apart from the
    training envs."""
    if isinstance(cfg, MazeOptions):
        return make_maze(cfg, num_envs, cfg.seed + 10**6)
    kwargs = env_kwargs(cfg) if isinstance(cfg, EnvOptions) else {}
    return envs.make_env(cfg.env, num_envs=num_envs, seed=cfg.seed + 10**6, **kwargs)


class NonFiniteError(RunError):
    """A loss or a parameter became NaN or infinite: the run stops, and the last checkpoint
    written before it is kept."""


class Stateful(Protocol):
    def state_dict(self) -> Any: ...

    def load_state_dict(self, state: Any, /) -> Any: ...


class Trainer:
    """Everything around a recipe's training loop but the algorithm itself.

    It restores ``--resume`` (every object in ``state``, the counters, the RNG), evaluates the
    deterministic policy every ``--eval-every`` frames on its own envs and keeps the state of
    the best evaluation in ``best.pt``, checkpoints every ``--checkpoint-every`` frames, logs,
    drives the progress bar, turns Ctrl-C and SIGTERM into a clean stop (inside
    ``with trainer:``; a ``RunError`` such as a dead worker is let through after a checkpoint),
    and ``finish()`` writes the last checkpoint, evaluates the final policy on
    ``--final-eval-episodes`` episodes and writes ``summary.json``. ``tags`` (say, the mode of
    a recipe) are stored in the checkpoints, and a resumed run must have the same::

        trainer = Trainer("ppo", cfg, state={"model": model, "optimizer": optimizer}, ...)
        with trainer:
            for batch in trainer.timed(collector, "collect"):
                ...  # the algorithm
                trainer.step(batch, {"loss/policy": ...}, updates=1)
        return trainer.finish()
    """

    def __init__(
        self,
        recipe: str,
        cfg: CommonOptions,
        *,
        state: dict[str, Stateful],
        eval_policy: TensorDictModuleBase,
        eval_env: EnvBase | None,
        counters: dict[str, float] | None = None,
        extra_eval: Callable[[], dict[str, float]] | None = None,
        tags: dict[str, str] | None = None,
    ) -> None:
        if cfg.total_frames is None:
            raise ValueError("total_frames is None: resolve it first (rlpipe.run.with_budget)")
        self.recipe, self.cfg, self.state = recipe, cfg, state
        self.total_frames: int = cfg.total_frames
        self.extra_eval = extra_eval
        self.eval_policy, self.eval_env = eval_policy, eval_env
        self.frames, self.updates = 0, 0
        self.counters: dict[str, float] = dict(counters or {})
        self.tags = dict(tags or {})
        modules = {k: v for k, v in state.items() if isinstance(v, torch.nn.Module)}
        self.shapes = {k: parameter_shapes(v) for k, v in modules.items()}
        self.best_return, self.best_frames = -math.inf, -1
        wall = 0.0
        if cfg.resume is not None:
            payload = load_checkpoint(cfg.resume, recipe=recipe, shapes=self.shapes)
            for key, value in self.tags.items():
                saved = payload.get("tags", {}).get(key)
                if saved != value:
                    raise OptionError(
                        f"--resume {cfg.resume}: written with {key} {saved!r}, not {value!r}"
                    )
            for name, obj in state.items():
                obj.load_state_dict(payload["state"][name])
            self.frames, self.updates = payload["frames"], payload["updates"]
            self.counters.update(payload["counters"])
            self.best_return, self.best_frames = payload.get("best", (-math.inf, -1))
            wall = payload["wall_time_s"]
            set_rng_state(payload["rng"])
        self.run = Run(
            recipe, cfg, total=self.total_frames, start_frames=self.frames, start_wall_s=wall
        )
        self.goal = GOALS.get(cfg.env)
        self.eval: tuple[float, float] = (math.nan, math.nan)
        self.final_eval: tuple[float, float] | None = None
        self.eval_frames = -1
        self._warned_save = False
        self.time_to_goal: float | None = None
        self.last_return = math.nan
        self.timers: dict[str, float] = defaultdict(float)
        self.interrupted = False
        self._next_eval = (self.frames // cfg.eval_every + 1) * cfg.eval_every
        self._next_log = 0
        self._next_checkpoint = (self.frames // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self._previous_sigterm: Any = None

    @property
    def remaining(self) -> int:
        """Frames still to collect."""
        return max(0, self.total_frames - self.frames)

    @property
    def log_due(self) -> bool:
        """Whether the next ``step`` logs its metrics (so a recipe can skip computing them)."""
        return self.frames >= self._next_log

    @property
    def best_path(self) -> Path:
        return self.run.dir / "best.pt"

    def __enter__(self) -> Trainer:
        self._previous_sigterm = signal.signal(signal.SIGTERM, raise_interrupt)
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: TracebackType | None,
    ) -> bool:
        signal.signal(signal.SIGTERM, self._previous_sigterm)
        if kind is not None and issubclass(kind, KeyboardInterrupt):
            self.interrupted = True
            return True
        if kind is not None and issubclass(kind, RunError) and not issubclass(kind, NonFiniteError):
            self.save()
        return False

    @contextmanager
    def time(self, name: str) -> Iterator[None]:
        """Add the block's wall time to ``time/<name>_s``."""
        tick = time.perf_counter()
        try:
            yield
        finally:
            self.timers[name] += time.perf_counter() - tick

    def timed(self, items: Iterable[T], name: str) -> Iterator[T]:
        """``items``, with the time spent producing each one added to ``time/<name>_s``."""
        iterator = iter(items)
        while True:
            with self.time(name):
                try:
                    item = next(iterator)
                except StopIteration:
                    return
            yield item

    def step(
        self,
        batch: TensorDictBase | None,
        metrics: dict[str, float] | None = None,
        *,
        frames: int | None = None,
        updates: int = 0,
        returns: list[float] | None = None,
    ) -> None:
        """Count a batch's frames (``batch.numel()`` unless ``frames``) and ``updates``, note
        the returns of the episodes it finished (or ``returns``, reported by workers), and,
        when due, log ``metrics`` (every ``--log-every`` frames), evaluate and checkpoint."""
        if frames is None:
            if batch is None:
                raise ValueError("step() needs a batch or frames=")
            frames = batch.numel()
        self.frames += frames
        self.updates += updates
        if batch is not None and ("next", "episode_reward") in batch.keys(True):
            done = batch.get(("next", "done")).squeeze(-1)
            if done.any():
                finished = batch.get(("next", "episode_reward")).squeeze(-1)[done]
                self.last_return = finished.double().mean().item()
        if returns:
            self.last_return = sum(returns) / len(returns)
        for key, value in (metrics or {}).items():
            if key.startswith("loss/") and not math.isfinite(value):
                raise NonFiniteError(
                    f"{key} is {value} at frame {self.frames}; the last checkpoint, written "
                    "before it, is kept (a lower --lr may help)"
                )
        if metrics is not None and self.frames >= self._next_log:
            self._next_log = (self.frames // self.cfg.log_every + 1) * self.cfg.log_every
            logged = {"train/episode_return": self.last_return, **metrics}
            logged.update({f"time/{k}_s": v for k, v in self.timers.items()})
            logged["time/fps"] = self.frames / max(self.run.elapsed(), 1e-9)
            self.run.log(self.frames, logged)
        self.run.progress(self.frames, ret=self.last_return, eval=self.eval[0])
        if self.frames >= self._next_eval:
            self.evaluate()
            self._next_eval = (self.frames // self.cfg.eval_every + 1) * self.cfg.eval_every
        if self.frames >= self._next_checkpoint:
            self.save()
            step = self.cfg.checkpoint_every
            self._next_checkpoint = (self.frames // step + 1) * step

    def evaluate(self, episodes: int | None = None) -> tuple[float, float]:
        """Mean and std of the deterministic policy's return over ``episodes`` (default
        ``--eval-episodes``); also logs what ``extra_eval()`` reports, under ``eval/``. A new
        best return writes ``best.pt``."""
        logged: dict[str, float] = {}
        with self.time("eval"):
            if self.eval_env is not None:
                mean, std = evaluate(
                    self.eval_policy,
                    self.eval_env,
                    max_steps=episode_limit(self.cfg),
                    episodes=episodes,
                )
                self.eval = (mean, std)
                logged = {"eval/return_mean": mean, "eval/return_std": std}
            if self.extra_eval is not None:
                logged.update({f"eval/{k}": v for k, v in self.extra_eval().items()})
        self.eval_frames = self.frames
        wall = self.run.elapsed()
        goal_met = self.goal is not None and self.eval[0] >= self.goal
        if self.time_to_goal is None and goal_met:
            self.time_to_goal = wall
        self.run.log(self.frames, {**logged, "time/wall_s": wall})
        if self.eval[0] > self.best_return:
            self.best_return, self.best_frames = self.eval[0], self.frames
            self.save(self.best_path)
        return self.eval

    def save(self, path: Path | None = None) -> None:
        """Write ``checkpoint.pt`` (or ``path``) in the run directory, atomically. A write that
        fails (a full disk, say) leaves the previous file intact, warns once and the run goes
        on."""
        path = self.run.checkpoint_path if path is None else path
        self._check_parameters()
        payload = {
            "recipe": self.recipe,
            "tags": self.tags,
            "shapes": self.shapes,
            "state": {name: obj.state_dict() for name, obj in self.state.items()},
            "frames": self.frames,
            "updates": self.updates,
            "counters": self.counters,
            "best": (self.best_return, self.best_frames),
            "eval_return": self.eval[0],
            "wall_time_s": self.run.elapsed(),
            "rng": rng_state(),
        }
        try:
            save_checkpoint(path, payload)
        except OSError as error:
            if not self._warned_save:
                print(
                    f"warning: could not write {path} ({error}); kept the previous one",
                    file=sys.stderr,
                )
                self._warned_save = True

    def _check_parameters(self) -> None:
        """Raise ``NonFiniteError`` if any module's parameter holds a NaN or an infinity."""
        for name, obj in self.state.items():
            if not isinstance(obj, torch.nn.Module):
                continue
            for key, tensor in obj.state_dict().items():
                if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                    raise NonFiniteError(
                        f"parameter {name}.{key} is not finite at frame {self.frames}; the last "
                        "checkpoint, written before it, is kept (a lower --lr may help)"
                    )

    def finish(self, **extra: Any) -> dict[str, Any]:
        """Checkpoint, evaluate the final policy on ``--final-eval-episodes`` episodes unless
        the run was stopped, write and print the summary; return it."""
        self.save()
        if not self.interrupted:
            episodes = self.cfg.final_eval_episodes
            if self.eval_env is not None and self.eval_env.batch_size.numel() < episodes:
                self.eval_env = make_eval_env(self.cfg, episodes)
            self.final_eval = self.evaluate(episodes)
        wall = self.run.elapsed()
        summary = {
            "env": self.cfg.env,
            "frames": self.frames,
            "updates": self.updates,
            "wall_time_s": wall,
            "fps": self.frames / max(wall, 1e-9),
            "eval_return_mean": _finite(self.eval[0]),
            "eval_return_std": _finite(self.eval[1]),
            "final_eval_return": _finite(self.final_eval[0] if self.final_eval else math.nan),
            "final_eval_episodes": self.cfg.final_eval_episodes if self.final_eval else None,
            "best_eval_return": _finite(self.best_return),
            "best_eval_frames": self.best_frames if self.best_frames >= 0 else None,
            "goal": self.goal,
            "time_to_goal_s": self.time_to_goal,
            "interrupted": self.interrupted,
            **{f"time_{k}_s": v for k, v in self.timers.items()},
            **extra,
        }
        summary = self.run.finish(summary)
        print(format_summary(summary))
        return summary


def _finite(value: float) -> float | None:
    """``value``, or None (JSON's null) where it is NaN or infinite."""
    return value if math.isfinite(value) else None


def raise_interrupt(signum: int, frame: object) -> None:
    """A signal handler that turns SIGTERM into the KeyboardInterrupt Ctrl-C raises."""
    raise KeyboardInterrupt


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as indented ``key: value`` lines, floats to 4 significant digits."""
    lines = [
        f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}" for k, v in summary.items()
    ]
    return "summary:\n" + "\n".join(lines)
