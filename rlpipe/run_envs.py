"""The envs a run builds from its options: ``make_run_env``, the one factory of training,
evaluation, worker and Ray envs, seeded from one table (``env_seed``); ``env_spec``, the
description a run writes to ``env.json`` so that ``rlpipe.runs.load_run`` can rebuild it."""

from __future__ import annotations

from typing import Any, Literal

from torchrl.envs import EnvBase

import envs
from envs.registry import env_record
from rlpipe.config import (
    MAZE_MAX_STEPS,
    CommonOptions,
    EnvOptions,
    MazeOptions,
    env_family,
)


def action_repeat(cfg: EnvOptions) -> int:
    """Control steps per agent step: ``--action-repeat`` (or the recipe's per-env default,
    ``with_env_defaults``), else 1."""
    return 1 if cfg.action_repeat is None else cfg.action_repeat


def env_kwargs(cfg: EnvOptions) -> dict[str, Any]:
    """The ``envs.make_env`` options these recipe options ask for."""
    if cfg.env == "maze":
        return {"max_steps": MAZE_MAX_STEPS}
    kwargs: dict[str, Any] = {} if cfg.backend is None else {"backend": cfg.backend}
    if env_family(cfg.env) == "cartpole":
        levels = cfg.discrete_actions
        if levels is None:
            levels = env_record(cfg.env).discrete_actions
        if levels:
            kwargs["discrete_actions"] = levels
        repeat = action_repeat(cfg)
        if repeat != 1:
            kwargs["action_repeat"] = repeat
    return kwargs


def episode_limit(cfg: CommonOptions) -> int:
    """The most steps an episode lasts in a recipe: the env record's limit (on the cart-pole
    tasks its control steps, divided by the action repeat)."""
    steps = env_record(cfg.env).episode_steps
    if env_family(cfg.env) == "cartpole" and isinstance(cfg, EnvOptions):
        return steps // action_repeat(cfg)
    return steps


EnvRole = Literal["train", "eval", "worker", "play"]

PLAY_SEED_OFFSET = 2 * 10**6
"""A played or recorded episode's env (``rlpipe.play``, ``--video-every``) is seeded
``--seed + PLAY_SEED_OFFSET``, apart from every env of training and evaluation."""


def env_seed(cfg: CommonOptions, role: EnvRole, rank: int = 0, generation: int = 0) -> int:
    """Every env's seed, from one table: ``train`` envs ``--seed``; ``eval`` envs ``--seed +
    10**6``; ``play`` envs ``--seed + PLAY_SEED_OFFSET``; ``worker`` ``rank``'s envs ``--seed +
    1000 (rank + 1)``, plus ``1_000_003 generation`` for the ``generation``-th replacement of
    the workers, so that a replaced worker does not replay the episodes its predecessor began
    with."""
    if role == "train":
        return int(cfg.seed)
    if role == "eval":
        return int(cfg.seed) + 10**6
    if role == "play":
        return int(cfg.seed) + PLAY_SEED_OFFSET
    if role == "worker":
        return int(cfg.seed) + 1000 * (rank + 1) + 1_000_003 * generation
    raise ValueError(f"role must be train, eval, play or worker, got {role!r}")


def make_run_env(
    cfg: CommonOptions,
    role: EnvRole,
    num_envs: int,
    *,
    rank: int = 0,
    generation: int = 0,
    max_steps: int | None = None,
    threads: int = 1,
) -> EnvBase:
    """``num_envs`` envs of the kind the options describe (``env_spec``), seeded for their
    ``role`` (``env_seed``): the one factory of training, evaluation, worker and Ray envs.
    ``max_steps`` replaces the maze's truncation; ``threads`` > 1 steps a MuJoCo cart-pole
    batch on that many threads (the same steps; other envs ignore it)."""
    spec = env_spec(cfg)
    if max_steps is not None:
        spec["max_steps"] = max_steps
    record = env_record(cfg.env)
    threaded = "threads" in record.make_options  # then backends[0], the default, exists
    if threads > 1 and threaded and spec.get("backend", record.backends[0]) == "mujoco":
        spec["threads"] = threads
    return envs.make_env(num_envs=num_envs, seed=env_seed(cfg, role, rank, generation), **spec)


def make_envs(cfg: EnvOptions, num_envs: int) -> tuple[EnvBase, EnvBase]:
    """The training envs (``num_envs``) and the evaluation envs (one per ``--eval-episodes``)."""
    return make_run_env(cfg, "train", num_envs), make_eval_env(cfg, cfg.eval_episodes)


def env_spec(cfg: CommonOptions) -> dict[str, Any]:
    """The evaluation env the options describe, as ``envs.make_env`` arguments less ``num_envs``
    and ``seed``: ``{"env_id": ..., **options}``. Runs write it to ``env.json`` so that a run
    directory can be replayed without the recipe (``rlpipe.runs.load_run``)."""
    if isinstance(cfg, MazeOptions):
        options: dict[str, Any] = {
            "max_steps": MAZE_MAX_STEPS,
            "slip": cfg.slip,
            "start": cfg.start,
        }
    else:
        options = env_kwargs(cfg) if isinstance(cfg, EnvOptions) else {}
    return {"env_id": cfg.env, **options}


def make_eval_env(cfg: CommonOptions, num_envs: int, *, threads: int = 1) -> EnvBase:
    """``num_envs`` evaluation envs of the kind the options describe (``threads``: as
    ``make_run_env``'s)."""
    return make_run_env(cfg, "eval", num_envs, threads=threads)
