"""``Trainer``: everything around a recipe's training loop but the algorithm itself (resume,
evaluation, ``best.pt``, checkpoints, logs, clean stops, the final evaluation and summary)."""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import math
import signal
import sys
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from rlpipe.checkpoint import (
    check_finite,
    env_description,
    load_checkpoint,
    parameter_shapes,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from rlpipe.clock import marks, since_start
from rlpipe.collectors.rollout import finished_returns
from rlpipe.config import GOALS, CommonOptions, whole_batches
from rlpipe.evaluation import EvalWorker, evaluate
from rlpipe.logs import Run, Timers, finite_or_none, format_summary
from rlpipe.options import NonFiniteError, RunError
from rlpipe.run_envs import env_spec, episode_limit, make_eval_env
from rlpipe.workers import WorkerDied


class Stateful(Protocol):
    def state_dict(self) -> Any: ...

    def load_state_dict(self, state: Any, /) -> Any: ...


class Trainer:
    """Everything around a recipe's training loop but the algorithm itself: ``--resume``
    (every object in ``state``, the counters, the RNG), an evaluation of the deterministic
    policy every ``--eval-every`` frames (the best one's state in ``best.pt``), checkpoints,
    logs and the progress bar, the collector's lifetime (``batches``), Ctrl-C and SIGTERM as a
    clean stop and any other error as a checkpoint, ``summary.json`` with the error,
    ``traceback.txt`` and a one-line ``RunError`` (inside ``with trainer:``), and ``finish()``:
    the last checkpoint, the final evaluation and ``summary.json``::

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
            raise ValueError(
                "total_frames is None: resolve it first (rlpipe.config.with_env_defaults)"
            )
        self.recipe, self.cfg, self.state = recipe, cfg, state
        self.total_frames: int = cfg.total_frames
        self.extra_eval = extra_eval
        self.eval_policy, self.eval_env = eval_policy, eval_env
        self.frames, self.updates = 0, 0
        self.counters: dict[str, float] = dict(counters or {})
        modules = {k: v for k, v in state.items() if isinstance(v, torch.nn.Module)}
        self.shapes = {k: parameter_shapes(v) for k, v in modules.items()}
        self.env_description = "" if eval_env is None else env_description(cfg.env, eval_env)
        self.env_spec = env_spec(cfg)
        """The env the options make (``env.json``); a resumed run must have been trained on
        it."""
        self.best_return, self.best_frames = -math.inf, -1
        self.goal_frames: int | None = None
        """Frames at the first evaluation that reached the env's goal (None until one has)."""
        self.time_to_goal: float | None = None
        self.startup_s = since_start()
        """Seconds from the process's start to the run's clock (imports, envs, model)."""
        self.first_frame_s: float | None = None
        self.keypress_to_goal_s: float | None = None
        """Seconds from the process's start to the first frames counted, and to the first
        evaluation that reached the goal (None until then, or where a resumed run had)."""
        wall = 0.0
        if cfg.resume is not None:
            payload = load_checkpoint(
                cfg.resume,
                recipe=recipe,
                shapes=self.shapes,
                env=self.env_description,
                env_spec=self.env_spec,
            )
            for name, obj in state.items():
                obj.load_state_dict(payload["state"][name])
            self.frames, self.updates = payload["frames"], payload["updates"]
            self.counters.update(payload["counters"])
            self.best_return, self.best_frames = payload.get("best", (-math.inf, -1))
            self.goal_frames, self.time_to_goal = payload.get("goal_reached", (None, None))
            wall = payload["wall_time_s"]
            set_rng_state(payload["rng"])
        self.start_frames = self.frames
        """Frames at the start of this process's run (a resumed run's, else 0)."""
        self.run = Run(
            recipe, cfg, total=self.total_frames, start_frames=self.frames, start_wall_s=wall
        )
        (self.run.dir / "env.json").write_text(json.dumps(self.env_spec, indent=2))
        self.goal = GOALS.get(cfg.env)
        self.eval: tuple[float, float] = (math.nan, math.nan)
        self.final_eval: tuple[float, float] | None = None
        self.eval_frames = -1
        self._warned_save = False
        self.last_return = math.nan
        self.timers = Timers()
        self.time, self.timed = self.timers.time, self.timers.timed
        """``with trainer.time("update"):`` and ``for x in trainer.timed(xs, "wait"):`` add
        their wall time to ``time/<name>_s``."""
        self.interrupted = False
        self._next_eval = next_multiple(self.frames, cfg.eval_every)
        self._next_log = 0
        self._next_checkpoint = next_multiple(self.frames, cfg.checkpoint_every)
        every = cfg.video_every
        self._next_video = 0 if every is None else next_multiple(self.frames, every)
        self._video_frames = -1
        self._previous_sigterm: Any = None
        self.background_eval = (
            background_eval and eval_env is not None and extra_eval is None and every is None
        )
        self._evaluator: EvalWorker | None = None
        self.collector: Any = None

    def record_restart(self, died: str, max_restarts: int) -> int:
        """Count the replacement of a worker that ``died`` (``train/worker_restarts``, logged
        and checkpointed) and return the new count, the replacement's generation; raise
        ``WorkerDied`` instead once ``max_restarts`` replacements are used."""
        restarts = int(self.counters.get("worker_restarts", 0))
        if restarts >= max_restarts:
            raise WorkerDied(f"{died}; {restarts} of --max-restarts {max_restarts} used")
        self.counters["worker_restarts"] = restarts + 1
        self.run.log(self.frames, {"train/worker_restarts": restarts + 1})
        print(f"{died}; replacing it ({restarts + 1} of --max-restarts {max_restarts})", flush=True)
        return restarts + 1

    @property
    def remaining(self) -> int:
        """Frames still to collect."""
        return max(0, self.total_frames - self.frames)

    @property
    def log_due(self) -> bool:
        """Whether the next ``step`` logs its metrics (so a recipe can skip computing them)."""
        return self.frames >= self._next_log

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
        self._shutdown_collector()
        self.interrupted = kind is not None and issubclass(kind, KeyboardInterrupt)
        evaluator, self._evaluator = self._evaluator, None
        if evaluator is not None:
            # A stop signal sent to the whole process group may have ended it too.
            ended = (WorkerDied,) if self.interrupted else ()
            with evaluator, contextlib.suppress(*ended):
                if kind is None or self.interrupted:
                    self._record(evaluator.results(wait=True))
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
        """After an error out of the loop: the checkpoint (unless the state is not finite),
        the traceback in ``traceback.txt`` and ``summary.json`` with the error."""
        if not isinstance(error, NonFiniteError) and self.frames > self.start_frames:
            with contextlib.suppress(NonFiniteError):
                self.save()
        (self.run.dir / "traceback.txt").write_text("".join(traceback.format_exception(error)))
        self.run.finish(self._summary(error=f"{type(error).__name__}: {error}"))

    def batches(
        self, make_collector: Callable[..., Any], frames_per_batch: int
    ) -> Iterator[TensorDictBase]:
        """The batches, ``[envs, time]``, of the collector that ``make_collector(total_frames)``
        builds for the frames still to collect (whole batches of ``frames_per_batch``; none once
        the budget is spent), their collection timed as ``time/collect_s``. The collector is
        ``self.collector`` meanwhile (for ``update_policy_weights_``), and is shut down however
        the loop ends (inside ``with trainer:``)."""
        from rlpipe.collectors.factory import env_batches  # the multiprocess and Ray backends

        if not self.remaining:
            return
        self.collector = make_collector(
            total_frames=whole_batches(self.remaining, frames_per_batch)
        )
        try:
            yield from self.timed(env_batches(self.collector), "collect")
        finally:
            self._shutdown_collector()

    def _shutdown_collector(self) -> None:
        collector, self.collector = self.collector, None
        if collector is not None:
            collector.shutdown()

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
        if self.first_frame_s is None and frames:
            self.first_frame_s = since_start()
        self.frames += frames
        self.updates += updates
        if batch is not None and ("next", "episode_reward") in batch.keys(True):
            finished = finished_returns(batch)
            if finished.numel():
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
            self._next_log = next_multiple(self.frames, self.cfg.log_every)
            logged = {"train/episode_return": self.last_return, **metrics}
            logged.update({f"time/{k}_s": v for k, v in self.timers.items()})
            logged["time/fps"] = self.frames / max(self.run.elapsed(), 1e-9)
            self.run.log(self.frames, logged)
        if self._evaluator is not None:
            self._record(self._evaluator.results())
        self.run.progress(self.frames, ret=self.last_return, eval=self.eval[0])
        if self.frames >= self._next_eval:
            if self.background_eval:
                self._submit()
            else:
                self.evaluate()
            self._next_eval = next_multiple(self.frames, self.cfg.eval_every)
        if self.frames >= self._next_checkpoint:
            self.save()
            self._next_checkpoint = next_multiple(self.frames, self.cfg.checkpoint_every)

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
        self._evaluated(self.frames, logged)
        if self._video_due():
            self.record_video()
        return self.eval

    def _evaluated(
        self, frames: int, logged: dict[str, float], payload: dict[str, Any] | None = None
    ) -> None:
        """Log an evaluation of the policy at ``frames`` (``self.eval`` holds its return), note
        the goal if it is the first to reach it, and write ``best.pt`` if it is the best yet:
        ``payload``, the state at ``frames``, or (None) the current state."""
        self.eval_frames = frames
        wall = self.run.elapsed()
        goal_met = self.goal is not None and self.eval[0] >= self.goal
        if self.goal_frames is None and goal_met:
            self.goal_frames, self.time_to_goal = frames, wall
            self.keypress_to_goal_s = since_start()
        self.run.log(frames, {**logged, "time/wall_s": wall})
        if self.eval[0] > self.best_return:
            self.best_return, self.best_frames = self.eval[0], frames
            self.save(self.run.dir / "best.pt", payload)

    def _submit(self) -> None:
        """Start an evaluation of the current policy in the ``EvalWorker`` (started at the
        first), keeping a copy of the state to write as ``best.pt`` if it is the best."""
        if self._evaluator is None:
            self._evaluator = EvalWorker(
                functools.partial(make_eval_env, self.cfg, self.cfg.eval_episodes),
                self.eval_policy,
                max_steps=episode_limit(self.cfg),
                threads=self.cfg.threads,
            )
        self._evaluator.submit(self.frames, copy.deepcopy(self._payload()))

    def _record(self, results: list[tuple[int, float, float, Any]]) -> None:
        """Log the ``EvalWorker``'s finished evaluations, as ``evaluate`` logs its own; their
        wall time (and a goal's time) is when the result came back."""
        for frames, mean, std, payload in results:
            self.eval = (mean, std)
            logged = {"eval/return_mean": mean, "eval/return_std": std}
            self._evaluated(frames, logged, payload)

    def _video_due(self) -> bool:
        """At the first evaluation at or after each multiple of ``--video-every``, and at the
        final one, once per frame count."""
        if self.cfg.video_every is None or self._video_frames == self.frames:
            return False
        return self.frames >= self._next_video or self.remaining == 0

    def record_video(self) -> Path:
        """One episode of the deterministic policy, rendered to ``videos/eval-<frames>.gif``;
        its return is logged as ``eval/video_return``."""
        from rlpipe.play import record_episode

        path = self.run.dir / "videos" / f"eval-{self.frames}.gif"
        with self.time("video"):
            total = record_episode(self.cfg, self.eval_policy, path)
        self._video_frames = self.frames
        if self.cfg.video_every is not None:
            self._next_video = next_multiple(self.frames, self.cfg.video_every)
        self.run.log(self.frames, {"eval/video_return": total})
        return path

    def save(self, path: Path | None = None, payload: dict[str, Any] | None = None) -> None:
        """Write ``checkpoint.pt`` (or ``path``) in the run directory, atomically: the current
        state, or ``payload`` (an earlier ``_payload()``) with the best evaluation and the goal
        as they are now. A write that fails (a full disk, say) leaves the previous file
        intact, warns once and the run goes on."""
        path = self.run.checkpoint_path if path is None else path
        if payload is None:
            check_finite(self.state, self.frames)
            payload = self._payload()
        else:
            payload = {
                **payload,
                "best": (self.best_return, self.best_frames),
                "goal_reached": (self.goal_frames, self.time_to_goal),
                "eval_return": self.eval[0],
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

    def _payload(self) -> dict[str, Any]:
        """What a checkpoint holds: the state's objects, the counters, the RNG."""
        return {
            "recipe": self.recipe,
            "shapes": self.shapes,
            "env": self.env_description,
            "env_spec": self.env_spec,
            "state": {name: obj.state_dict() for name, obj in self.state.items()},
            "frames": self.frames,
            "updates": self.updates,
            "counters": self.counters,
            "best": (self.best_return, self.best_frames),
            "goal_reached": (self.goal_frames, self.time_to_goal),
            "eval_return": self.eval[0],
            "wall_time_s": self.run.elapsed(),
            "rng": rng_state(),
        }

    def finish(self, **extra: Any) -> dict[str, Any]:
        """Checkpoint, evaluate the final policy on ``--final-eval-episodes`` episodes unless
        the run was stopped, write and print the summary; return it."""
        self.save()
        if not self.interrupted:
            episodes = self.cfg.final_eval_episodes
            if self.eval_env is not None and self.eval_env.batch_size.numel() < episodes:
                self.eval_env = make_eval_env(self.cfg, episodes)
            self.final_eval = self.evaluate(episodes)
        summary = self.run.finish(self._summary(**extra))
        print(format_summary(summary))
        return summary

    def _summary(self, **extra: Any) -> dict[str, Any]:
        """What ``summary.json`` holds: the counts, evaluations, goal and timers, ``extra``."""
        wall = self.run.elapsed()
        return {
            "env": self.cfg.env,
            "frames": self.frames,
            "updates": self.updates,
            "wall_time_s": wall,
            "fps": self.frames / max(wall, 1e-9),
            "eval_return_mean": finite_or_none(self.eval[0]),
            "eval_return_std": finite_or_none(self.eval[1]),
            "final_eval_return": finite_or_none(
                self.final_eval[0] if self.final_eval else math.nan
            ),
            "final_eval_episodes": self.cfg.final_eval_episodes if self.final_eval else None,
            "best_eval_return": finite_or_none(self.best_return),
            "best_eval_frames": self.best_frames if self.best_frames >= 0 else None,
            "goal": self.goal,
            "time_to_goal_s": self.time_to_goal,
            "frames_to_goal": self.goal_frames,
            "interrupted": self.interrupted,
            "startup_imports_s": marks().get("imports"),
            "startup_s": self.startup_s,
            "first_frame_s": self.first_frame_s,
            "keypress_to_goal_s": self.keypress_to_goal_s,
            **{f"time_{k}_s": v for k, v in self.timers.items()},
            **extra,
        }


def next_multiple(frames: int, every: int) -> int:
    """The first multiple of ``every`` after ``frames``."""
    return (frames // every + 1) * every


def raise_interrupt(signum: int, frame: object) -> None:
    """A signal handler that turns SIGTERM into the KeyboardInterrupt Ctrl-C raises."""
    raise KeyboardInterrupt
