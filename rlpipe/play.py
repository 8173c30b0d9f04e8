"""Watch a trained policy: play a run's policy deterministically, print its returns, and write
a video of it.

    python -m rlpipe.play runs/a3c-cartpole-balance-20261215-120000 --out balance.mp4
    python -m rlpipe.play RUN_DIR --checkpoint best --episodes 3 --out swingup.gif
    python -m rlpipe.play runs/q_learning-maze-... --out maze.gif
    python -m rlpipe.play RUN_DIR --out still.png   # 5 frames side by side

The policy and env come from the run directory (``rlpipe.runs.load_run``). The cart-pole is
drawn by MuJoCo off-screen (``envs.render``; rendering a cart-pole task always uses the
``mujoco`` backend, whose physics is dm-control's to the bit); CartPole-v1 and the maze are drawn
with Pillow and matplotlib. On the maze the frames show the learned values and greedy arrows
under the agent. Videos play in real time by default: 100 frames/s of dm-control's 10 ms
control steps divided by the action repeat, 50 on CartPole-v1 (gymnasium's 20 ms step), 4 on
the maze.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

import envs
from envs.maze import MazeEnv
from envs.render import HEIGHT, WIDTH, base_env, check_size, frame
from rlpipe.run_envs import PLAY_SEED_OFFSET, env_seed, env_spec
from rlpipe.runs import CHECKPOINTS, LoadedRun, load_run
from rlpipe.video import check_video_path, write_video

if TYPE_CHECKING:
    from rlpipe.config import CommonOptions


def real_time_fps(spec: dict[str, Any]) -> float:
    """Frames per second at which a video of the env ``spec`` (``env.json``) plays in real time."""
    env_id = str(spec["env_id"])
    if env_id.startswith("cartpole-"):
        return 100.0 / int(spec.get("action_repeat", 1))
    return 50.0 if env_id == "CartPole-v1" else 4.0


def render_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """``spec`` on the backend that ``envs.render`` draws: the cart-pole tasks on ``mujoco``
    (dm-control's physics to the bit), CartPole-v1 on ``numpy`` (gymnasium's equations)."""
    env_id = str(spec["env_id"])
    if env_id.startswith("cartpole-"):
        return {**spec, "backend": "mujoco"}
    if env_id == "CartPole-v1":
        return {**spec, "backend": "numpy"}
    return dict(spec)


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


def maze_tables(run: LoadedRun, env: EnvBase) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(V, greedy actions)`` over the maze's cells from a Q-value policy, else None."""
    inner = base_env(env)
    if not isinstance(inner, MazeEnv) or run.recipe not in ("q_learning", "sarsa", "dqn"):
        return None
    states = inner.model.num_states
    observation = torch.eye(states, dtype=torch.float32)
    q = run.policy(TensorDict({"observation": observation}, batch_size=[states])).get(
        "action_value"
    )
    return q.max(-1).values.double(), q.argmax(-1)


def _frame(env: EnvBase, tables: Any, height: int, width: int) -> np.ndarray:
    inner = base_env(env)
    if tables is not None and isinstance(inner, MazeEnv):
        values, actions = tables
        return inner.model.frame(
            agent=inner.cell(0), values=values, policy=actions, height=height, width=width
        )
    return frame(env, 0, height=height, width=width)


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


def play(
    run_dir: str | Path,
    *,
    checkpoint: str = "last",
    episodes: int = 1,
    out: Path | None = None,
    fps: float | None = None,
    seed: int | None = None,
    max_steps: int | None = None,
    height: int = HEIGHT,
    width: int = WIDTH,
) -> dict[str, Any]:
    """Play ``episodes`` episodes of the run's deterministic policy; with ``out``, render every
    step (the reset state first) and write them to that ``.gif`` or ``.mp4``. Returns the
    episodes' returns and lengths, the frame count and the video's path."""
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"--episodes must be an int >= 1, got {episodes!r}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {max_steps}")
    if out is not None:
        check_video_path(out)
        check_size(height, width)
    run = load_run(run_dir, checkpoint=checkpoint)
    overrides: dict[str, Any] = {} if max_steps is None else {"max_steps": max_steps}
    play_seed = int(run.config.get("seed", 0)) + PLAY_SEED_OFFSET if seed is None else seed
    env = envs.make_env(num_envs=1, seed=play_seed, **{**render_spec(run.env_spec), **overrides})
    tables = maze_tables(run, env) if out is not None else None
    draw = None if out is None else functools.partial(_frame, env, tables, height, width)
    frames: list[np.ndarray] = []
    returns: list[float] = []
    lengths: list[int] = []
    for _ in range(episodes):
        total, steps, episode_frames = play_episode(env, run.policy, draw)
        frames += episode_frames
        returns.append(total)
        lengths.append(steps)
        print(f"episode {len(returns)}: return {total:.1f} over {steps} steps", flush=True)
    env.close()
    result: dict[str, Any] = {
        "run_dir": str(run.dir),
        "recipe": run.recipe,
        "env": run.env_id,
        "checkpoint": checkpoint,
        "checkpoint_frames": run.frames,
        "returns": returns,
        "lengths": lengths,
        "mean_return": sum(returns) / len(returns),
        "frames": len(frames),
        "video": None,
    }
    if out is not None:
        rate = real_time_fps(run.env_spec) if fps is None else fps
        written, rate = write_video(frames, out, fps=rate)
        result.update(video=str(out), video_frames=written, video_fps=rate)
        print(f"wrote {out}: {written} frames of {width}x{height} at {rate:g} frames/s")
    print(
        f"{run.recipe} on {run.env_id} ({checkpoint} checkpoint, {run.frames:,} frames): "
        f"mean return {result['mean_return']:.1f} over {episodes} episode(s)"
    )
    return result


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m rlpipe.play",
        description="Play a run's trained policy deterministically; print its returns and "
        "write a video of it.",
    )
    parser.add_argument("run_dir", type=Path, help="a run directory (runs/<recipe>-<env>-<time>)")
    parser.add_argument(
        "--checkpoint",
        choices=list(CHECKPOINTS),
        default="last",
        help="last: checkpoint.pt, the policy the run ended with; best: best.pt, the policy of "
        "its best periodic evaluation (default: last)",
    )
    parser.add_argument("--episodes", type=int, default=1, help="episodes to play (default 1)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write a video here (.gif or .mp4), or a .png strip of 5 frames evenly spaced "
        "over the episodes (default: none)",
    )
    parser.add_argument(
        "--fps", type=float, default=None, help="video frame rate (default: real time)"
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"seed of the played env (default: the run's seed + {PLAY_SEED_OFFSET:,})",
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="cut episodes at this many steps"
    )
    parser.add_argument("--height", type=int, default=HEIGHT, help=f"pixels (default {HEIGHT})")
    parser.add_argument("--width", type=int, default=WIDTH, help=f"pixels (default {WIDTH})")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.fps is not None and (not math.isfinite(args.fps) or args.fps <= 0):
        print(f"error: --fps must be > 0, got {args.fps}", file=sys.stderr)
        return 2
    try:
        play(
            args.run_dir,
            checkpoint=args.checkpoint,
            episodes=args.episodes,
            out=args.out,
            fps=args.fps,
            seed=args.seed,
            max_steps=args.max_steps,
            height=args.height,
            width=args.width,
        )
    except (ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
