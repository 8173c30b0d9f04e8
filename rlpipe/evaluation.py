"""Evaluation of the deterministic policy: ``evaluate`` (its mean return on a batch of envs, in
this process), ``EvalWorker`` (the same in a worker process of its own, on the policy's
latest weights, while the learner goes on), ``Evaluations`` (a run's schedule of them: when,
where, the best, the goal, the videos) and ``record_episode`` (one episode to a video)."""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import multiprocessing.connection
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

import envs
from envs.registry import GOALS, env_record
from envs.render import frame
from rlpipe.clock import since_start
from rlpipe.collectors.rollout import RolloutCollector, tensor_env
from rlpipe.logs import Run, Timers, finite_or_none
from rlpipe.processes.workers import PolicyWorker, WorkerDied
from rlpipe.run_envs import env_seed, env_spec, episode_limit, make_eval_env
from rlpipe.video import write_video

if TYPE_CHECKING:
    from rlpipe.config import CommonOptions


def evaluate(
    policy: TensorDictModuleBase,
    env: EnvBase,
    *,
    max_steps: int,
    episodes: int | None = None,
    tensor_path: bool = True,
) -> tuple[float, float]:
    """Mean and standard deviation of the deterministic policy's episode returns.

    ``env`` holds a batch of envs, and each rollout counts each env's first episode; rollouts
    are repeated until ``episodes`` returns are in (default: one rollout, one episode per env).
    Episodes still running after ``max_steps`` count with their return so far. Where the env
    steps on plain tensors the returns are a ``RolloutCollector``'s ``first_returns()`` (the
    same values as TorchRL's ``env.rollout``, several times faster, no step stored);
    ``tensor_path=False``, or a policy that is a plain callable on TensorDicts, takes TorchRL's
    rollout.
    """
    wanted = env.batch_size.numel() if episodes is None else episodes
    found: list[torch.Tensor] = []
    fast = tensor_path and tensor_env(env) is not None and isinstance(policy, TensorDictModuleBase)
    while sum(len(e) for e in found) < wanted:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            if fast:
                collector = RolloutCollector(
                    env,
                    policy,
                    frames_per_batch=env.batch_size.numel() * max_steps,
                    exploration_type=ExplorationType.DETERMINISTIC,
                    device=_device_of(policy),
                )
                found.append(collector.first_returns().reshape(-1))
                continue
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


EVAL_NICENESS = 5
"""How much lower than the learner's an evaluation worker's scheduling priority is: on a busy
machine it takes the cores' spare time rather than the learner's."""


def _evaluations(
    policy: TensorDictModuleBase,
    load: Callable[[int], None],
    conn: multiprocessing.connection.Connection,
    *,
    make_env: Callable[[], EnvBase],
    max_steps: int,
) -> None:
    """``EvalWorker``'s process: for each frame count received, ``evaluate`` the weights the
    learner pushed and send back ``("evaluated", (frames, mean, std))``."""
    env = make_env()
    while True:
        frames = conn.recv()
        load(0)
        conn.send(("evaluated", (frames, *evaluate(policy, env, max_steps=max_steps))))


class EvalWorker:
    """Evaluations in a process of their own (a ``PolicyWorker``), on a copy of ``policy`` and
    envs of their own (``make_env()``): ``submit(frames, payload)`` hands it the policy's
    current weights, and ``results()`` gives the ``(frames, mean, std, payload)`` of the
    evaluations that have finished since (``payload``: what the caller kept with it, the state
    to save if it is the best). One runs at a time: ``submit`` waits for the one before
    (``pending``). The process runs at a lower priority (``EVAL_NICENESS``) and ends with the
    learner."""

    def __init__(
        self,
        make_env: Callable[[], EnvBase],
        policy: TensorDictModuleBase,
        *,
        max_steps: int,
        threads: int = 1,
    ) -> None:
        self.worker = PolicyWorker(
            "evaluation worker",
            _evaluations,
            policy,
            threads=threads,
            niceness=EVAL_NICENESS,
            make_env=make_env,
            max_steps=max_steps,
        )
        self.process = self.worker.process
        self.pending: int | None = None
        self._payload: Any = None
        self._done: list[tuple[int, float, float, Any]] = []

    def submit(self, frames: int, payload: Any = None) -> None:
        if self.pending is not None:
            self._take()
        self.worker.push()
        self.worker.conn.send(frames)
        self.pending, self._payload = frames, payload

    def _take(self) -> None:
        _, (frames, mean, std) = self.worker.receive()
        self._done.append((frames, mean, std, self._payload))
        self.pending, self._payload = None, None

    def results(self, *, wait: bool = False) -> list[tuple[int, float, float, Any]]:
        """The evaluations finished since the last call; ``wait``: the pending one too."""
        if self.pending is not None and (wait or self.worker.conn.poll()):
            self._take()
        done, self._done = self._done, []
        return done

    def close(self, timeout: float = 10.0) -> None:
        self.worker.close(timeout)

    def __enter__(self) -> EvalWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _device_of(module: TensorDictModuleBase) -> torch.device:
    """Where ``module``'s parameters are (the CPU for a module without any)."""
    parameter = next(iter(module.parameters()), None)
    return torch.device("cpu") if parameter is None else parameter.device


def real_time_fps(spec: dict[str, Any]) -> float:
    """Frames per second at which a video of the env ``spec`` (``env.json``) plays in real time:
    its record's control rate over the action repeat."""
    return env_record(str(spec["env_id"])).control_hz / int(spec.get("action_repeat", 1))


def render_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """``spec`` on the backend that ``envs.render`` draws (the env record's: the cart-pole
    tasks on ``mujoco``, dm-control's physics to the bit; CartPole-v1 on ``numpy``,
    gymnasium's equations)."""
    backend = env_record(str(spec["env_id"])).render_backend
    return dict(spec) if backend is None else {**spec, "backend": backend}


def play_episode(
    env: EnvBase,
    policy: TensorDictModuleBase,
    draw: Callable[[], np.ndarray] | None = None,
) -> tuple[float, int, list[np.ndarray]]:
    """One episode of ``policy`` on env 0 of ``env`` (a batch of one), acting deterministically;
    ``draw()`` renders the state after the reset and after every step. Returns the episode's
    return, its length and the frames."""
    frames: list[np.ndarray] = []
    total, steps = 0.0, 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td: TensorDictBase = env.reset()
        if draw is not None:
            frames.append(draw())
        while True:
            td = env.step(policy(td))
            total += float(td.get(("next", "reward")).sum())
            steps += 1
            if draw is not None:
                frames.append(draw())
            if bool(td.get(("next", "done")).any()):
                return total, steps, frames
            td = step_mdp(td)


def record_episode(cfg: CommonOptions, policy: TensorDictModuleBase, path: Path) -> float:
    """One episode of ``policy`` on the env ``cfg`` describes, seeded for play (``env_seed``),
    rendered to ``path`` in real time; its return."""
    spec = env_spec(cfg)
    env = envs.make_env(num_envs=1, seed=env_seed(cfg, "play"), **render_spec(spec))
    try:
        total, _, frames = play_episode(env, policy, lambda: frame(env))
        write_video(frames, path, fps=real_time_fps(spec))
    finally:
        env.close()
    return total


ENVS_PER_THREAD = 8
"""The final evaluation's envs per MuJoCo thread: with fewer, a thread's share of the physics
is smaller than what synchronising it costs each step."""


def final_threads(episodes: int) -> int:
    """MuJoCo threads for the final evaluation's ``episodes`` envs: it runs once the run's
    workers and collectors have stopped, so it may take the CPUs this process may use, one
    per ``ENVS_PER_THREAD`` envs (the same returns, in less time: benchmarks/evaluation.py)."""
    affinity = getattr(os, "sched_getaffinity", None)  # Linux; elsewhere every CPU
    cpus = len(affinity(0)) if affinity is not None else os.cpu_count() or 1
    return max(1, min(cpus, episodes // ENVS_PER_THREAD))


def next_multiple(frames: int, every: int) -> int:
    """The first multiple of ``every`` after ``frames``."""
    return (frames // every + 1) * every


class Evaluations:
    """A run's evaluations of its deterministic policy: every ``--eval-every`` frames, on
    ``env`` in this process (``evaluate``), or, with ``background``, in an ``EvalWorker``
    while learning goes on (``step`` hands it the weights, and logs what came back); what
    ``extra()`` reports too, under ``eval/``; the best return (``save_best(payload)`` writes
    its state as ``best.pt``: the state the evaluation saw, or None for the current one); the
    first evaluation to reach the env's goal (its frames, the run's seconds and the seconds
    from the keypress); the videos of ``--video-every``. A resumed run's ``resumed`` payload
    brings its best and its goal."""

    def __init__(
        self,
        cfg: CommonOptions,
        policy: TensorDictModuleBase,
        env: EnvBase | None,
        *,
        run: Run,
        timers: Timers,
        save_best: Callable[[dict[str, Any] | None], None],
        snapshot: Callable[[], dict[str, Any]],
        extra: Callable[[], dict[str, float]] | None = None,
        background: bool = False,
        frames: int = 0,
        resumed: dict[str, Any] | None = None,
    ) -> None:
        self.cfg, self.policy, self.env, self.extra = cfg, policy, env, extra
        self.run, self.timers, self.save_best, self.snapshot = run, timers, save_best, snapshot
        self.background = (
            background and env is not None and extra is None and cfg.video_every is None
        )
        self.goal = GOALS.get(cfg.env)
        self.last: tuple[float, float] = (math.nan, math.nan)
        self.final: tuple[float, float] | None = None
        self.best_return, self.best_frames = (resumed or {}).get("best", (-math.inf, -1))
        self.goal_frames: int | None
        self.time_to_goal: float | None
        self.goal_frames, self.time_to_goal = (resumed or {}).get("goal_reached", (None, None))
        """Frames and the run's seconds at the first evaluation that reached the goal."""
        self.keypress_to_goal_s: float | None = None
        """Seconds from this process's start to it (None until then, or where a resumed run
        had reached it before)."""
        self.frames = frames
        self._last = frames
        every = cfg.video_every
        self._next_video = 0 if every is None else next_multiple(frames, every)
        self._video_frames = -1
        self.worker: EvalWorker | None = None

    def every(self, train_return: float = math.nan) -> int:
        """Frames between evaluations: ``--eval-every`` while the run approaches its goal
        (its training episodes return ``--eval-near`` of it, and no evaluation has reached it
        yet), else ``--eval-every-far``."""
        far = self.cfg.eval_every_far or self.cfg.eval_every
        if self.goal is None:
            return self.cfg.eval_every
        near = train_return >= self.cfg.eval_near * self.goal or self.cfg.eval_near == 0.0
        return self.cfg.eval_every if near and self.goal_frames is None else far

    def due(self, frames: int, train_return: float = math.nan) -> bool:
        """Whether a periodic evaluation is due at ``frames``: the first step past a multiple
        of ``every(train_return)`` that lies at least half of it after the last evaluation (a
        switch to the near cadence evaluates at once, and not again a few thousand frames
        later), before ``--total-frames`` (there the final evaluation follows)."""
        every, total = self.every(train_return), self.cfg.total_frames
        if total is not None and frames >= total:
            return False
        first = -(-(self._last + every // 2) // every) * every
        return frames > self._last and frames >= first

    def step(self, frames: int, train_return: float = math.nan) -> None:
        """At ``frames`` (``train_return``: the training episodes' latest mean return): log
        the background evaluations that finished, and evaluate (or submit one) when due."""
        self.frames = frames
        if self.worker is not None:
            self._record(self.worker.results())
        if not self.due(frames, train_return):
            return
        self._last = frames
        if self.background:
            self._submit()
        else:
            self.evaluate()

    def evaluate(self, episodes: int | None = None, *, final: bool = False) -> tuple[float, float]:
        """Mean and std of the deterministic policy's return over ``episodes`` (default
        ``--eval-episodes``), in this process, logged; ``final``: the run's last (its
        episodes on an env of that many, ``--final-eval-episodes``)."""
        if final and episodes and self.env is not None and self.env.batch_size.numel() < episodes:
            self.env = make_eval_env(self.cfg, episodes, threads=final_threads(episodes))
        logged: dict[str, float] = {}
        with self.timers.time("eval"):
            if self.env is not None:
                self.last = evaluate(
                    self.policy, self.env, max_steps=episode_limit(self.cfg), episodes=episodes
                )
                logged = {"eval/return_mean": self.last[0], "eval/return_std": self.last[1]}
            if self.extra is not None:
                logged.update({f"eval/{k}": v for k, v in self.extra().items()})
        self._logged(self.frames, logged)
        if self._video_due(final):
            self.record_video()
        if final:
            self.final = self.last
        return self.last

    def _logged(self, frames: int, logged: dict[str, float], payload: Any = None) -> None:
        wall = self.run.elapsed()
        if self.goal_frames is None and self.goal is not None and self.last[0] >= self.goal:
            self.goal_frames, self.time_to_goal = frames, wall
            self.keypress_to_goal_s = since_start()
        self.run.log(frames, {**logged, "time/wall_s": wall})
        if self.last[0] > self.best_return:
            self.best_return, self.best_frames = self.last[0], frames
            self.save_best(payload)

    def _submit(self) -> None:
        if self.worker is None:
            assert self.env is not None
            self.worker = EvalWorker(
                functools.partial(make_eval_env, self.cfg, self.cfg.eval_episodes),
                self.policy,
                max_steps=episode_limit(self.cfg),
                threads=self.cfg.threads,
            )
        self.worker.submit(self.frames, copy.deepcopy(self.snapshot()))

    def _record(self, results: list[tuple[int, float, float, Any]]) -> None:
        """Log the worker's finished evaluations as ``evaluate`` logs its own; their wall time
        (and a goal's) is when the result came back."""
        for frames, mean, std, payload in results:
            self.last = (mean, std)
            self._logged(frames, {"eval/return_mean": mean, "eval/return_std": std}, payload)

    def close(self, *, wait: bool, stopped: bool) -> None:
        """End the background worker; ``wait``: log its pending evaluation first (a stop
        signal sent to the whole process group, ``stopped``, may have ended it too)."""
        worker, self.worker = self.worker, None
        if worker is not None:
            with worker, contextlib.suppress(*((WorkerDied,) if stopped else ())):
                if wait:
                    self._record(worker.results(wait=True))

    def _video_due(self, final: bool) -> bool:
        if self.cfg.video_every is None or self._video_frames == self.frames:
            return False
        return self.frames >= self._next_video or final

    def record_video(self) -> Path:
        """One episode of the deterministic policy, rendered to ``videos/eval-<frames>.gif``;
        its return is logged as ``eval/video_return``."""
        path = self.run.dir / "videos" / f"eval-{self.frames}.gif"
        with self.timers.time("video"):
            total = record_episode(self.cfg, self.policy, path)
        self._video_frames = self.frames
        if self.cfg.video_every is not None:
            self._next_video = next_multiple(self.frames, self.cfg.video_every)
        self.run.log(self.frames, {"eval/video_return": total})
        return path

    def progress(self) -> dict[str, Any]:
        """What a checkpoint keeps of them: the best, the goal and the last return."""
        return {
            "best": (self.best_return, self.best_frames),
            "goal_reached": (self.goal_frames, self.time_to_goal),
            "eval_return": self.last[0],
        }

    def summary(self) -> dict[str, Any]:
        """Their entries of ``summary.json``."""
        return {
            "eval_return_mean": finite_or_none(self.last[0]),
            "eval_return_std": finite_or_none(self.last[1]),
            "final_eval_return": finite_or_none(self.final[0] if self.final else math.nan),
            "final_eval_episodes": self.cfg.final_eval_episodes if self.final else None,
            "best_eval_return": finite_or_none(self.best_return),
            "best_eval_frames": self.best_frames if self.best_frames >= 0 else None,
            "goal": self.goal,
            "time_to_goal_s": self.time_to_goal,
            "frames_to_goal": self.goal_frames,
        }
