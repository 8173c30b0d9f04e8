"""A run's directory: ``config.json``, the metrics log, the progress bar and ``summary.json``.

A run directory holds ``config.json`` (the options), ``metrics.csv`` (long format: one row per
``frames, wall_time_s, key, value``, readable by ``python -m rlpipe.plot``), ``checkpoint.pt``
(the last state), ``best.pt`` (the state of the best evaluation) and ``summary.json``. With
``--logger tensorboard|wandb|mlflow`` every metric also goes to TorchRL's logger of that name
(``torchrl.record.loggers``): TensorBoard's event files in ``tensorboard/``, MLflow's store in
``mlruns/``, a W&B run named after the directory.

metrics.csv is rlpipe's own, not TorchRL's ``CSVLogger``: that one writes a file per metric of
``step, value`` rows, without the wall time that ``python -m rlpipe.plot --x wall_time_s`` and
the seed benchmark's time to goal read (``tests/test_plot.py`` shows its layout).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections import defaultdict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any, TypeVar

from torchrl.record.loggers import Logger, MLFlowLogger, TensorboardLogger, WandbLogger
from tqdm import tqdm

from rlpipe.config import CommonOptions

T = TypeVar("T")


class Timers(defaultdict[str, float]):
    """Wall seconds spent in each named part of a loop (logged as ``time/<name>_s``)."""

    def __init__(self) -> None:
        super().__init__(float)

    @contextmanager
    def time(self, name: str) -> Iterator[None]:
        """Add the block's wall time to ``name``."""
        tick = time.perf_counter()
        try:
            yield
        finally:
            self[name] += time.perf_counter() - tick

    def timed(self, items: Iterable[T], name: str) -> Iterator[T]:
        """``items``, with the time spent producing each one added to ``name``."""
        iterator = iter(items)
        while True:
            with self.time(name):
                try:
                    item = next(iterator)
                except StopIteration:
                    return
            yield item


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
        path = self.dir / "metrics.csv"
        fresh = not path.exists() or cfg.resume is None
        self._csv_file = path.open("w" if fresh else "a", newline="")
        self._csv = csv.writer(self._csv_file)
        if fresh:
            self._csv.writerow(["frames", "wall_time_s", "key", "value"])
        self.logger = torchrl_logger(cfg.logger, self.dir)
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
            self._csv.writerow([frames, f"{wall:.3f}", key, repr(value)])
            if self.logger is not None:
                self.logger.log_scalar(key, value, step=frames)
        self._csv_file.flush()

    def progress(self, frames: int, **postfix: float) -> None:
        self.bar.update(frames - self.bar.n)
        shown = {k: f"{v:.4g}" for k, v in postfix.items() if not math.isnan(v)}
        self.bar.set_postfix(shown, refresh=False)

    def finish(self, summary: dict[str, Any]) -> dict[str, Any]:
        self.bar.close()
        summary = {"algorithm": self.recipe, **summary, "log_dir": str(self.dir)}
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))
        self._csv_file.close()
        if self.logger is not None:
            self.logger.close()
        return summary


def torchrl_logger(kind: str, run_dir: Path) -> Logger | None:
    """TorchRL's logger of ``kind`` (``tensorboard``, ``wandb``, ``mlflow``) for a run
    directory, or None for ``csv`` (metrics.csv alone)."""
    if kind == "csv":
        return None
    name = run_dir.resolve().name
    if kind == "tensorboard":
        return TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir))
    if kind == "wandb":
        return WandbLogger(exp_name=name, save_dir=str(run_dir))
    if kind == "mlflow":
        return MLFlowLogger(exp_name=name, tracking_uri=(run_dir / "mlruns").resolve().as_uri())
    raise ValueError(f"logger must be csv, tensorboard, wandb or mlflow, got {kind!r}")


def finite_or_none(value: float) -> float | None:
    """``value``, or None (JSON's null) where it is NaN or infinite."""
    return value if math.isfinite(value) else None


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as indented ``key: value`` lines, floats to 4 significant digits."""
    lines = [
        f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}" for k, v in summary.items()
    ]
    return "summary:\n" + "\n".join(lines)
