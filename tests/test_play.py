"""Watching what was learned: frames of every env, videos, run directories loaded back, and
``python -m rlpipe.play`` end to end on a tiny PPO run and a tiny maze run."""

import itertools
import json
import runpy
import sys

import numpy as np
import pytest
import torch
from PIL import Image
from torchrl.envs.utils import ExplorationType, set_exploration_type

import envs
from envs.render import cartpole_v1_frame, frame
from rlpipe import play as play_module
from rlpipe import value_iteration
from rlpipe.options import OptionError
from rlpipe.runs import load_run
from rlpipe.video import VideoUnavailable, write_video
from tests.conftest import load_recipe, logged, tiny_options


@pytest.fixture
def rendering(monkeypatch):
    """Off-screen MuJoCo rendering through EGL (the test session switches it off by default)."""
    monkeypatch.setenv("MUJOCO_GL", "egl")


def tiny_run(name, tmp_path, **overrides):
    """A run of ``tests.conftest.tiny_options``; its directory."""
    recipe, cfg = tiny_options(name, tmp_path, **overrides)
    recipe.main(cfg)
    return cfg.log_dir


def gif_frames(path):
    image = Image.open(path)
    frames = []
    for index in range(image.n_frames):
        image.seek(index)
        frames.append(np.asarray(image.convert("RGB")))
    return frames


def test_the_mujoco_cart_pole_is_drawn_and_moves(rendering):
    env = envs.make_env("cartpole-swingup", num_envs=2, seed=0, discrete_actions=5)
    td = env.reset()
    first = frame(env, 0, height=60, width=80)
    assert first.shape == (60, 80, 3) and first.dtype == np.uint8
    assert first.std() > 10, "a blank image"
    for _ in range(20):
        td = env.step(td.set("action", torch.full((2,), 4)))
        td = td["next"]
    later = frame(env, 0, height=60, width=80)
    assert np.abs(later.astype(int) - first.astype(int)).sum() > 0, "the pole did not move"


def test_no_backend_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    env = envs.make_env("cartpole-balance", num_envs=1, seed=0)
    env.reset()
    with pytest.raises(envs.gl.RenderingUnavailable, match="MUJOCO_GL"):
        frame(env, 0, height=60, width=80)


def test_cartpole_v1_and_the_maze_are_drawn_where_they_stand():
    upright = cartpole_v1_frame(np.zeros(4), 2.4, 60, 80)
    tilted = cartpole_v1_frame(np.array([1.0, 0.0, 0.2, 0.0]), 2.4, 60, 80)
    assert upright.shape == (60, 80, 3) and (upright != tilted).any()
    maze = envs.make_env("maze", num_envs=1, seed=0)
    model = envs.MazeModel.from_layout()
    assert (model.frame(agent=0) != model.frame(agent=5)).any()
    maze.reset()
    assert frame(maze, 0).shape == (240, 320, 3)
    with pytest.raises(IndexError, match="index 3"):
        frame(maze, 3)


def test_the_greedy_path_follows_the_exact_solution():
    model = envs.MazeModel.from_layout()
    solution = value_iteration(model.P, model.R, model.terminal, gamma=0.9)
    start = model.index(1, 1)
    path = model.greedy_path(solution.Q, start)
    assert path[0] == start and model.kinds[path[-1]] == "goal"
    assert len(path) == 6, "five moves from (1, 1) to the goal at (4, 3) around the wall"


def test_videos_keep_their_frames_size_and_speed(tmp_path):
    frames = [np.full((24, 32, 3), 10 * i, dtype=np.uint8) for i in range(10)]
    written, fps = write_video(frames, tmp_path / "a.gif", fps=10)
    assert (written, fps) == (10, 10)
    read = gif_frames(tmp_path / "a.gif")
    assert len(read) == 10 and read[0].shape == (24, 32, 3)
    assert Image.open(tmp_path / "a.gif").info["duration"] == 100
    written, fps = write_video(frames, tmp_path / "fast.gif", fps=100)
    assert (written, fps) == (5, 50), "a GIF above 50 frames/s keeps every k-th frame"
    written, _ = write_video(frames, tmp_path / "a.mp4", fps=10)
    assert written == 10 and (tmp_path / "a.mp4").stat().st_size > 0
    written, _ = write_video(frames, tmp_path / "strip.png", fps=10)
    strip = np.asarray(Image.open(tmp_path / "strip.png").convert("RGB"))
    assert written == 5 and strip.shape == (24, 5 * 32, 3)
    assert [int(strip[0, 32 * i, 0]) for i in range(5)] == [0, 20, 40, 70, 90], "evenly spaced"
    with pytest.raises(ValueError, match=r"'\.avi'.*accepted: \.gif, \.mp4, \.png"):
        write_video(frames, tmp_path / "a.avi", fps=10)
    with pytest.raises(ValueError, match="one size"):
        write_video([frames[0], frames[0][:10]], tmp_path / "b.gif", fps=10)


def test_mp4_without_imageio_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(VideoUnavailable, match=r"rlpipe\[video\]"):
        write_video([np.zeros((16, 16, 3), np.uint8)], tmp_path / "a.mp4", fps=10)


def test_play_records_a_tiny_ppo_run_on_the_cart_pole(tmp_path, rendering, capsys):
    run_dir = tiny_run("ppo", tmp_path, env="cartpole-swingup", action_repeat=1)
    assert json.loads((run_dir / "env.json").read_text()) == {
        "env_id": "cartpole-swingup",
        "discrete_actions": 5,
    }
    out = tmp_path / "swingup.gif"
    code = play_module.main(
        [str(run_dir), "--max-steps", "12", "--out", str(out), "--height", "48", "--width", "64"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "episode 1: return" in printed and "over 12 steps" in printed
    frames = gif_frames(out)
    assert len(frames) == 7, "13 frames (the reset and 12 steps) at 100/s, every 2nd kept"
    assert frames[0].shape == (48, 64, 3)
    assert all((a != b).any() for a, b in itertools.pairwise(frames))


def test_play_replays_a_maze_run_and_its_returns_match_the_policy(tmp_path, capsys):
    run_dir = tiny_run("q_learning", tmp_path, total_frames=4000, eval_every=2000)
    result = play_module.play(run_dir, episodes=2, out=tmp_path / "maze.gif")
    assert result["recipe"] == "q_learning" and result["env"] == "maze"
    assert len(result["returns"]) == 2 and result["video_frames"] == sum(result["lengths"]) + 2
    run = load_run(run_dir)
    env = run.make_env(num_envs=1, seed=result_seed(run_dir))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(100, run.policy)
    assert rollout["next", "reward"].sum().item() == pytest.approx(result["returns"][0])
    assert Image.open(tmp_path / "maze.gif").size == (320, 240)


def result_seed(run_dir):
    return json.loads((run_dir / "config.json").read_text())["seed"] + play_module.PLAY_SEED_OFFSET


def test_load_run_refuses_what_it_cannot_load(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_run(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="checkpoint must be one of last, best, got 'first'"):
        load_run(tmp_path, checkpoint="first")
    with pytest.raises(ValueError, match=r"no config\.json"):
        load_run(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"recipe": "td_evaluation"}))
    (tmp_path / "env.json").write_text(json.dumps({"env_id": "maze"}))
    values = {"state": {"values": {"weight": torch.zeros(3)}}, "frames": 0}
    torch.save(values, tmp_path / "checkpoint.pt")
    with pytest.raises(
        ValueError, match="'td_evaluation' leaves no policy to load: its checkpoint holds values"
    ):
        load_run(tmp_path)


def test_load_run_rebuilds_the_policy_of_a_recipe_it_was_not_told_about(tmp_path):
    """What is rebuilt follows the checkpoint: a recipe written outside the repository that
    saves its Q-table as ``qnet`` plays back like q_learning.py's."""
    recipe, cfg = tiny_options("q_learning", tmp_path)
    recipe.main(cfg)
    config = json.loads((cfg.log_dir / "config.json").read_text())
    (cfg.log_dir / "config.json").write_text(json.dumps({**config, "recipe": "expected_sarsa"}))
    run = load_run(cfg.log_dir)
    saved = torch.load(cfg.log_dir / "checkpoint.pt", weights_only=True)["state"]["qnet"]
    assert run.recipe == "expected_sarsa" and saved.keys() == run.policy.state_dict().keys()
    assert all(torch.equal(run.policy.state_dict()[key], saved[key]) for key in saved)


def test_play_help_and_bad_options(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "argv", ["rlpipe.play", "--help"])
    monkeypatch.delitem(sys.modules, "rlpipe.play")
    with pytest.raises(SystemExit) as exited:
        runpy.run_module("rlpipe.play", run_name="__main__")
    assert exited.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--checkpoint", "--episodes", "--out", "--fps", "--max-steps"):
        assert flag in out
    assert play_module.main([str(tmp_path), "--out", str(tmp_path / "x.avi")]) == 2
    assert "accepted: .gif, .mp4" in capsys.readouterr().err
    assert play_module.main([str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes must be an int >= 1, got 0" in capsys.readouterr().err
    assert play_module.main([str(tmp_path), "--max-steps", "0"]) == 2
    assert "--max-steps must be >= 1, got 0" in capsys.readouterr().err
    assert play_module.main([str(tmp_path), "--fps", "0"]) == 2
    assert "--fps must be > 0, got 0.0" in capsys.readouterr().err
    assert play_module.main([str(tmp_path), "--out", str(tmp_path / "x.gif"), "--height", "8"]) == 2
    assert "at least 16x16 pixels, got 8x320" in capsys.readouterr().err


def test_video_every_records_the_evaluations_and_the_final_policy(tmp_path):
    run_dir = tiny_run("ppo", tmp_path, env="CartPole-v1", video_every=128)
    videos = sorted(p.name for p in (run_dir / "videos").iterdir())
    assert videos == ["eval-128.gif", "eval-256.gif"], "one at 128 frames, one of the final policy"
    frames = gif_frames(run_dir / "videos" / "eval-256.gif")
    assert frames[0].shape == (240, 320, 3) and len(frames) >= 2
    returns = [v for _, v in logged(run_dir)["eval/video_return"]]
    assert len(returns) == 2 and all(r >= 1 for r in returns)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["time_video_s"] > 0


def test_a_bad_video_every_is_named(tmp_path):
    ppo = load_recipe("ppo")
    with pytest.raises(OptionError, match="--video-every must be"):
        ppo.main(ppo.Options(env="CartPole-v1", video_every=0, log_dir=tmp_path / "x"))
