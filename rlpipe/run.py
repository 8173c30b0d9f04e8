"""Run machinery shared by the learning recipes: common options, logs, progress, evaluation,
checkpoints and the summary.

A run directory holds ``config.json`` (the options), ``metrics.csv`` (long format: one row per
``frames, wall_time_s, key, value``, readable by ``python -m rlpipe.plot``; or TensorBoard event
files with ``--logger tensorboard``), ``checkpoint.pt`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

import envs
from rlpipe.options import OptionError


@dataclass
class CommonOptions:
    env: str = "cartpole-balance"
    """Environment id: maze, cartpole-balance, cartpole-balance_sparse, cartpole-swingup,
    cartpole-swingup_sparse or CartPole-v1."""
    total_frames: int = 1_000_000
    """Environment steps to train for (all workers together)."""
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
    logger: Literal["csv", "tensorboard"] = "csv"
    """Where metrics go: metrics.csv, or TensorBoard event files (pip install tensorboard)."""
    no_progress: bool = False
    """Hide the progress bar (it is hidden anyway when stderr is not a terminal)."""
    resume: Path | None = None
    """Continue from this checkpoint (.pt), in its run directory unless --log-dir is given."""
    checkpoint_every: int = 200_000
    """Write a checkpoint every this many frames (also at the end and on Ctrl-C)."""


def check_common(cfg: CommonOptions) -> None:
    """Validate the common options before any work; each error names its option."""
    if cfg.env not in envs.ENV_IDS:
        raise OptionError(f"--env must be one of {', '.join(envs.ENV_IDS)}, got {cfg.env!r}")
    for name in ("total_frames", "eval_every", "eval_episodes", "checkpoint_every"):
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
    """Write ``payload`` atomically: to a temporary file, then rename over ``path``."""
    tmp = path.with_suffix(".pt.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, *, recipe: str, shapes: dict[str, list[int]]) -> dict[str, Any]:
    """Load a checkpoint written by ``recipe`` for networks of these parameter ``shapes``."""
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as error:
        raise OptionError(f"--resume {path}: not a readable checkpoint ({error})") from None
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


def evaluate(policy: TensorDictModuleBase, env: EnvBase, *, max_steps: int) -> tuple[float, float]:
    """Mean and standard deviation of the deterministic policy's episode returns.

    ``env`` holds one env per episode (batch ``[episodes]``); each one's first episode counts.
    Episodes still running after ``max_steps`` count with their return so far.
    """
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    returns = rollout["next", "episode_reward"].squeeze(-1)
    first = torch.where(done.any(-1), done.float().argmax(-1), done.shape[-1] - 1)
    episode = returns.gather(-1, first.unsqueeze(-1)).squeeze(-1).double()
    std = episode.std(unbiased=False).item() if episode.numel() > 1 else 0.0
    return episode.mean().item(), std


class Run:
    """One run's directory, logger, progress bar and summary.

    ``log(frames, metrics)`` writes namespaced metrics (``train/``, ``eval/``, ``loss/``,
    ``time/``); ``finish(summary)`` writes ``summary.json`` and returns it.
    """

    def __init__(self, recipe: str, cfg: CommonOptions, *, total: int, start_frames: int = 0):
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
        self.start = time.perf_counter()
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
