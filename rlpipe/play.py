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
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase

import envs
from envs.maze import MazeEnv
from envs.render import HEIGHT, WIDTH, base_env, check_size, frame
from rlpipe.evaluation import play_episode, real_time_fps, render_spec
from rlpipe.run_envs import PLAY_SEED_OFFSET
from rlpipe.runs import CHECKPOINTS, LoadedRun, load_run
from rlpipe.video import check_video_path, write_video


def maze_tables(run: LoadedRun, env: EnvBase) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(V, greedy actions)`` over the maze's cells from a Q-value policy, else None."""
    inner = base_env(env)
    if not isinstance(inner, MazeEnv) or "action_value" not in run.policy.out_keys:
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
