"""``Trainer``: the bookkeeping of a recipe's training loop (frames, updates, the log's
cadence, clean stops, the failure path, the summary). Its parts are their modules' objects:
``Evaluations`` (rlpipe.evaluation) evaluate the policy, ``Checkpoints`` (rlpipe.checkpoint)
resume and save the run's state."""

from __future__ import annotations

import contextlib
import json
import math
import signal
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from rlpipe.checkpoint import Checkpoints, Stateful, check_finite, env_description
from rlpipe.clock import Startup
from rlpipe.collectors.rollout import Collection, finished_returns
from rlpipe.config import CommonOptions
from rlpipe.evaluation import Evaluations, next_multiple
from rlpipe.logs import Run, Timers, format_summary
from rlpipe.options import NonFiniteError, RunError
from rlpipe.run_envs import env_spec


@dataclass(frozen=True)
class Collected:
    """What workers that keep their batches report to ``Trainer.step``: the frames they
    collected and the returns of the episodes they finished."""

    frames: int
    returns: list[float]

    @classmethod
    def of(cls, batch: TensorDictBase) -> Collected:
        """A batch's frames and the returns of the episodes it finished."""
        if ("next", "episode_reward") not in batch.keys(True):
            return cls(batch.numel(), [])
        return cls(batch.numel(), finished_returns(batch).double().tolist())


def check_finite_losses(metrics: dict[str, float], frames: int) -> None:
    """A ``NonFiniteError`` if a ``loss/`` entry of ``metrics`` is NaN or infinite."""
    for key, value in metrics.items():
        if key.startswith("loss/") and not math.isfinite(value):
            raise NonFiniteError(
                f"{key} is {value} at frame {frames}; the last checkpoint, written before it, "
                "is kept (a lower --lr may help)"
            )


class Trainer:
    """The bookkeeping around a recipe's loop: ``--resume`` (``checkpoints``), ``step``
    (frames and updates counted, logs every ``--log-every`` frames, ``evaluations`` and
    checkpoints when due), the collector's lifetime (``batches``), Ctrl-C and SIGTERM as a
    clean stop, the failure path (inside ``with trainer:``), and ``finish()``::

        trainer = Trainer("ppo", cfg, state={"model": model, "optimizer": optimizer}, ...)
        with trainer:
            for batch in trainer.batches(make_collector, frames_per_batch):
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
        background_eval: bool = False,
    ) -> None:
        if cfg.total_frames is None:
            raise ValueError("total_frames is None: resolve it first (rlpipe.harness.resolve)")
        self.cfg, self.total_frames = cfg, cfg.total_frames
        self.counters: dict[str, float] = dict(counters or {})
        description = "" if eval_env is None else env_description(cfg.env, eval_env)
        self.checkpoints = Checkpoints(recipe, state, env=description, env_spec=env_spec(cfg))
        self.startup = Startup()
        resumed = None if cfg.resume is None else self.checkpoints.resume(cfg.resume)
        progress = resumed or {"frames": 0, "updates": 0, "wall_time_s": 0.0, "counters": {}}
        self.frames, self.updates = progress["frames"], progress["updates"]
        self.counters.update(progress["counters"])
        self.start_frames = self.frames
        """Frames at the start of this process's run (a resumed run's, else 0)."""
        wall = progress["wall_time_s"]
        self.run = Run(
            recipe, cfg, total=cfg.total_frames, start_frames=self.frames, start_wall_s=wall
        )
        (self.run.dir / "env.json").write_text(json.dumps(self.checkpoints.env_spec, indent=2))
        self.timers = Timers()
        self.time, self.timed = self.timers.time, self.timers.timed
        """``with trainer.time("update"):`` and ``for x in trainer.timed(xs, "wait"):`` add
        their wall time to ``time/<name>_s``."""
        self.evaluations = Evaluations(
            cfg,
            eval_policy,
            eval_env,
            run=self.run,
            timers=self.timers,
            save_best=lambda payload: self.save(self.run.dir / "best.pt", payload),
            snapshot=self._payload,
            extra=extra_eval,
            background=background_eval,
            frames=self.frames,
            resumed=resumed,
        )
        self.last_return = math.nan
        self.interrupted = False
        self._next_log = 0
        self._next_checkpoint = next_multiple(self.frames, cfg.checkpoint_every)
        self._previous_sigterm: Any = None
        self.collection = Collection()

    @property
    def best_return(self) -> float:
        return self.evaluations.best_return

    @property
    def remaining(self) -> int:
        """Frames still to collect."""
        return max(0, self.total_frames - self.frames)

    @property
    def log_due(self) -> bool:
        """Whether the next ``step`` logs its metrics (so a recipe can skip computing them)."""
        return self.frames >= self._next_log

    def log(self, metrics: dict[str, float]) -> None:
        """Log ``metrics`` at the frames so far."""
        self.run.log(self.frames, metrics)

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
        self.collection.shutdown()
        self.interrupted = kind is not None and issubclass(kind, KeyboardInterrupt)
        self.evaluations.close(wait=kind is None or self.interrupted, stopped=self.interrupted)
        if self.interrupted:
            return True
        if not isinstance(error, Exception):
            return False
        self._fail(error)
        if isinstance(error, RunError):
            return False
        if self.frames == self.start_frames:
            # Nothing trained yet: most likely an error of the recipe's own code, which its
            # traceback shows, and which a --resume would only repeat.
            return False
        raise RunError(
            f"{type(error).__name__}: {error} (checkpoint, summary.json and traceback.txt in "
            f"{self.run.dir}; --resume {self.run.dir} continues the run)"
        ) from error

    def _fail(self, error: Exception) -> None:
        """After an error out of the loop: the checkpoint (unless the state is not finite, or
        nothing was trained), the traceback in ``traceback.txt`` and ``summary.json`` with
        the error."""
        if not isinstance(error, NonFiniteError) and self.frames > self.start_frames:
            with contextlib.suppress(NonFiniteError):
                self.save()
        (self.run.dir / "traceback.txt").write_text("".join(traceback.format_exception(error)))
        self.run.finish(self._summary(error=f"{type(error).__name__}: {error}"))

    def batches(
        self, make_collector: Callable[..., Any], frames_per_batch: int
    ) -> Iterator[TensorDictBase]:
        """The batches of ``make_collector(total_frames)``'s collector for the frames still to
        collect (``Collection``), timed as ``time/collect_s``."""
        return self.collection.batches(make_collector, frames_per_batch, self.remaining, self.timed)

    @property
    def collector(self) -> Any:
        """The collector whose batches are being read (None outside ``batches``)."""
        return self.collection.collector

    def step(
        self,
        collected: TensorDictBase | Collected,
        metrics: dict[str, float] | None = None,
        *,
        updates: int = 0,
    ) -> None:
        """Count what was ``collected`` (a batch, or what workers report) and ``updates``, note
        the returns of the episodes it finished, and, when due, log ``metrics`` (every
        ``--log-every`` frames), evaluate and checkpoint."""
        if not isinstance(collected, Collected):
            collected = Collected.of(collected)
        if collected.frames:
            self.startup.first_frame()
        self.frames += collected.frames
        self.updates += updates
        if collected.returns:
            self.last_return = sum(collected.returns) / len(collected.returns)
        check_finite_losses(metrics or {}, self.frames)
        if metrics is not None and self.frames >= self._next_log:
            self._next_log = next_multiple(self.frames, self.cfg.log_every)
            logged = {"train/episode_return": self.last_return, **metrics}
            logged.update({f"time/{k}_s": v for k, v in self.timers.items()})
            logged["time/fps"] = self.frames / max(self.run.elapsed(), 1e-9)
            self.run.log(self.frames, logged)
        self.evaluations.step(self.frames, self.last_return)
        self.run.progress(self.frames, ret=self.last_return, eval=self.evaluations.last[0])
        if self.frames >= self._next_checkpoint:
            self.save()
            self._next_checkpoint = next_multiple(self.frames, self.cfg.checkpoint_every)

    def save(self, path: Path | None = None, payload: dict[str, Any] | None = None) -> None:
        """Write ``checkpoint.pt`` (or ``path``): the current state, or ``payload`` (an
        earlier ``_payload()``) with the evaluations' best and goal as they are now."""
        if payload is None:
            check_finite(self.checkpoints.state, self.frames)
            payload = self._payload()
        else:
            payload = {**payload, **self.evaluations.progress()}
        self.checkpoints.save(self.run.checkpoint_path if path is None else path, payload)

    def _payload(self) -> dict[str, Any]:
        return self.checkpoints.payload(
            frames=self.frames,
            updates=self.updates,
            counters=self.counters,
            wall_time_s=self.run.elapsed(),
            **self.evaluations.progress(),
        )

    def finish(self, **extra: Any) -> dict[str, Any]:
        """Checkpoint, evaluate the final policy on ``--final-eval-episodes`` episodes unless
        the run was stopped, write and print the summary; return it."""
        self.save()
        if not self.interrupted:
            self.evaluations.evaluate(self.cfg.final_eval_episodes, final=True)
        summary = self.run.finish(self._summary(**extra))
        print(format_summary(summary))
        return summary

    def _summary(self, **extra: Any) -> dict[str, Any]:
        """What ``summary.json`` holds: the counts, evaluations, start-up and timers, ``extra``."""
        wall = self.run.elapsed()
        return {
            "env": self.cfg.env,
            "frames": self.frames,
            "updates": self.updates,
            "wall_time_s": wall,
            "fps": self.frames / max(wall, 1e-9),
            **self.evaluations.summary(),
            "interrupted": self.interrupted,
            **self.startup.summary(),
            "keypress_to_goal_s": self.evaluations.keypress_to_goal_s,
            **{f"time_{k}_s": v for k, v in self.timers.items()},
            **extra,
        }


def raise_interrupt(signum: int, frame: object) -> None:
    """A signal handler that turns SIGTERM into the KeyboardInterrupt Ctrl-C raises."""
    raise KeyboardInterrupt
