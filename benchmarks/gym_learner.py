"""A gymnasium library's own learner on rlpipe's cart-pole ids: Stable-Baselines3's PPO.

Trains ``stable_baselines3.PPO("MlpPolicy", ...)`` with its default hyperparameters on
``rlpipe/cartpole-<task>-v0`` (``--num-envs`` copies in SB3's ``DummyVecEnv``, as ``make_vec_env``
builds them), or with ``--backend dm_control`` on dm-control itself through shimmy
(``dm_control/cartpole-<task>-v0``, its dict observation flattened to the same 5 floats, the
action repeated ``--action-repeat`` times with the rewards summed), one run per seed, each in a
process of its own (``--parallel`` at once). Every ``--eval-every`` steps a callback evaluates
the deterministic policy on ``--eval-episodes`` fresh episodes of the same env
(``evaluate_policy``); a seed reaches the goal when an evaluation's mean return is at least
``--goal`` (950 for the balance tasks, the goal of rlpipe's own recipes). Writes
``results/gym-learner-<task>[-dm_control].md`` (a row per seed, and reached / run) and
``.json`` (every evaluation).

Stable-Baselines3 is not a dependency of rlpipe: ``pip install stable-baselines3`` first (and
``pip install --no-deps shimmy`` for ``--backend dm_control``).

    python benchmarks/gym_learner.py --seeds 0 1 2 3 4
    python benchmarks/gym_learner.py --seeds 0 1 2 3 4 --backend dm_control
    python benchmarks/gym_learner.py --task swingup --goal 800 --total-steps 1000000
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import tyro

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass
class Options:
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    """One run per seed."""
    task: str = "balance"
    """The cart-pole task: balance, balance_sparse, swingup or swingup_sparse."""
    backend: Literal["rlpipe", "dm_control"] = "rlpipe"
    """rlpipe's id, or dm-control's own env through shimmy."""
    goal: float = 950.0
    """Mean evaluation return a seed must reach."""
    total_steps: int = 300_000
    """Env steps each run trains for at most (it stops at the goal)."""
    num_envs: int = 8
    """Envs in SB3's DummyVecEnv."""
    action_repeat: int = 2
    """The id's ``action_repeat`` (control steps a step; returns stay in [0, 1000])."""
    eval_every: int = 20_000
    """Env steps between evaluations."""
    eval_episodes: int = 5
    """Episodes an evaluation averages."""
    parallel: int = 2
    """Runs at once, each in a process of its own with one torch thread."""
    out_dir: Path = RESULTS
    """Where the table and the JSON file are written."""


class ActionRepeat(gym.Wrapper[Any, Any, Any, Any]):
    """Each step applies the action ``repeat`` times and returns the summed reward."""

    def __init__(self, env: gym.Env[Any, Any], repeat: int) -> None:
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        total = 0.0
        for _ in range(self.repeat):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return observation, total, terminated, truncated, info


def dm_control_env(task: str, action_repeat: int) -> gym.Env[Any, Any]:
    """dm-control's cart-pole through shimmy, observations flattened (position, velocity)."""
    import shimmy

    gym.register_envs(shimmy)
    env = gym.make(f"dm_control/cartpole-{task}-v0")
    env = gym.wrappers.FlattenObservation(env)
    env = gym.wrappers.TransformObservation(
        env, lambda o: o.astype(np.float32), env.observation_space
    )
    return ActionRepeat(env, action_repeat)


def run_seed(cfg: Options, seed: int) -> dict[str, Any]:
    """Train one seed; its evaluations and when (steps, seconds) it reached the goal."""
    import torch

    torch.set_num_threads(1)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    import envs

    env_id: Any = envs.GYM_IDS[cfg.task]
    kwargs = {"action_repeat": cfg.action_repeat}
    if cfg.backend == "dm_control":
        env_id, kwargs = dm_control_env, {"task": cfg.task, **kwargs}
    start = time.perf_counter()
    train = make_vec_env(env_id, n_envs=cfg.num_envs, seed=seed, env_kwargs=kwargs)
    evaluation = make_vec_env(env_id, n_envs=1, seed=seed + 10_000, env_kwargs=kwargs)
    evaluations: list[dict[str, float]] = []

    class Evaluate(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_eval = cfg.eval_every

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next_eval:
                return True
            self.next_eval += cfg.eval_every
            mean, std = evaluate_policy(
                self.model, evaluation, n_eval_episodes=cfg.eval_episodes, deterministic=True
            )
            evaluations.append(
                {
                    "steps": self.num_timesteps,
                    "wall_s": time.perf_counter() - start,
                    "return_mean": float(mean),
                    "return_std": float(std),
                }
            )
            return mean < cfg.goal

    model = PPO("MlpPolicy", train, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=cfg.total_steps, callback=Evaluate())
    reached = next((e for e in evaluations if e["return_mean"] >= cfg.goal), None)
    return {
        "seed": seed,
        "reached": reached is not None,
        "steps_to_goal": None if reached is None else reached["steps"],
        "time_to_goal_s": None if reached is None else reached["wall_s"],
        "best_return": max((e["return_mean"] for e in evaluations), default=float("nan")),
        "steps": model.num_timesteps,
        "wall_s": time.perf_counter() - start,
        "evaluations": evaluations,
    }


def _cpu() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return names[0] if names else platform.processor() or platform.machine()


def _median(values: list[float]) -> str:
    return f"{statistics.median(values):,.0f}" if values else "-"


def write(cfg: Options, runs: list[dict[str, Any]]) -> str:
    import stable_baselines3

    reached = [r for r in runs if r["reached"]]
    command = "python benchmarks/gym_learner.py " + " ".join(sys.argv[1:])
    name = f"rlpipe/cartpole-{cfg.task}-v0"
    if cfg.backend == "dm_control":
        name = f"dm_control/cartpole-{cfg.task}-v0 (shimmy)"
    lines = [
        f"# Stable-Baselines3 PPO on {name}",
        "",
        f"`{command.strip()}`; stable-baselines3 {stable_baselines3.__version__}, PPO's default "
        f"hyperparameters, {cfg.num_envs} envs, action_repeat={cfg.action_repeat}, evaluation "
        f"every {cfg.eval_every:,} steps over {cfg.eval_episodes} deterministic episodes; "
        f"{cfg.parallel} runs at once on {_cpu()}. "
        f"Steps are env steps ({cfg.action_repeat} control steps each).",
        "",
        "| seed | reached | steps to goal | seconds to goal | best evaluation | steps run |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in runs:
        steps = "-" if r["steps_to_goal"] is None else f"{r['steps_to_goal']:,}"
        seconds = "-" if r["time_to_goal_s"] is None else f"{r['time_to_goal_s']:.0f}"
        lines.append(
            f"| {r['seed']} | {'yes' if r['reached'] else 'no'} | {steps} | {seconds} | "
            f"{r['best_return']:.1f} | {r['steps']:,} |"
        )
    lines += [
        "",
        f"Reached {cfg.goal:g}: {len(reached)} / {len(runs)}; median steps to goal "
        f"{_median([r['steps_to_goal'] for r in reached])}, median seconds "
        f"{_median([r['time_to_goal_s'] for r in reached])} (of the seeds that reached it).",
    ]
    table = "\n".join(lines) + "\n"
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    suffix = "" if cfg.backend == "rlpipe" else f"-{cfg.backend}"
    stem = cfg.out_dir / f"gym-learner-{cfg.task}{suffix}"
    stem.with_suffix(".md").write_text(table)
    meta = {**asdict(cfg), "out_dir": str(cfg.out_dir), "command": command.strip()}
    stem.with_suffix(".json").write_text(json.dumps({"meta": meta, "runs": runs}, indent=2))
    return table


def main(cfg: Options) -> None:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        sys.exit("error: this benchmark needs Stable-Baselines3: pip install stable-baselines3")
    import envs

    if cfg.task not in envs.GYM_IDS:
        sys.exit(f"error: unknown task {cfg.task!r}; known: {', '.join(envs.GYM_IDS)}")
    if cfg.parallel < 1:
        sys.exit(f"error: --parallel must be >= 1, got {cfg.parallel}")
    runs: list[dict[str, Any]] = []
    with ProcessPoolExecutor(cfg.parallel) as pool:
        futures = [pool.submit(run_seed, cfg, seed) for seed in cfg.seeds]
        for future in futures:
            run = future.result()
            runs.append(run)
            print(
                f"seed {run['seed']}: reached={run['reached']} steps={run['steps_to_goal']} "
                f"best={run['best_return']:.1f} wall={run['wall_s']:.0f}s",
                flush=True,
            )
    print(write(cfg, runs))


if __name__ == "__main__":
    main(tyro.cli(Options, description=__doc__))
