"""The learning recipes: tiny runs on every env they support, options, logs, checkpoints,
resume, determinism and clean stops."""

import json
import os
import runpy
import signal
import sys
import time

import pytest
import torch

import envs
from benchmarks._processes import group_members
from rlpipe import config
from rlpipe.config import with_env_defaults
from rlpipe.options import OptionError
from rlpipe.runs import load_run
from rlpipe.schedules import LearningRate
from tests.conftest import RECIPES, load_recipe, logged, spawn, tiny_options

CONTINUOUS = ("cartpole-swingup", {"discrete_actions": 0})
POLICY_ENVS = [
    ("CartPole-v1", {}),
    ("cartpole-balance", {}),
    CONTINUOUS,
    ("maze", {}),
]
MATRIX = [
    *[(name, env, extra) for name in ("a2c", "ppo", "reinforce") for env, extra in POLICY_ENVS],
    *[(name, env, {}) for name in ("dqn",) for env in ("CartPole-v1", "cartpole-balance", "maze")],
    *[(name, "maze", {}) for name in ("q_learning", "sarsa", "td_evaluation")],
]
"""The recipes run on each env they support."""
TESTED_ELSEWHERE = {
    "a3c": "tests/test_a3c.py",
    "ga3c": "tests/test_a3c.py",
    "value_iteration": "tests/test_value_iteration_recipe.py",
}
LEARNING = sorted(set(RECIPES) - {"value_iteration"})
"""The trainer-driven recipes (value_iteration.py solves the maze's model exactly)."""
CASES = [
    *MATRIX,
    *[
        (name, load_recipe(name).Options().env, {})
        for name in RECIPES
        if name not in {case[0] for case in MATRIX} | set(TESTED_ELSEWHERE)
    ],
]
"""Every recipe in recipes/: a new one runs on its default env with no list to edit."""
SUMMARY_KEYS = {
    "algorithm",
    "env",
    "frames",
    "wall_time_s",
    "eval_return_mean",
    "eval_return_std",
    "final_eval_return",
    "best_eval_return",
    "best_eval_frames",
    "goal",
    "time_to_goal_s",
    "frames_to_goal",
    "startup_imports_s",
    "startup_s",
    "first_frame_s",
    "keypress_to_goal_s",
    "interrupted",
}
"""What every learning recipe's summary holds, A3C's included (tests/test_a3c.py)."""


@pytest.mark.parametrize(("name", "env", "extra"), CASES)
def test_recipe_trains_on_a_tiny_budget(name, env, extra, tmp_path):
    recipe, cfg = tiny_options(name, tmp_path, env=env, **extra)
    summary = recipe.main(cfg)
    assert set(summary) >= SUMMARY_KEYS
    assert summary["algorithm"] == name and summary["env"] == env
    assert summary["frames"] >= 256
    assert summary["updates"] >= 1
    assert json.loads((cfg.log_dir / "summary.json").read_text()) == summary
    assert json.loads((cfg.log_dir / "config.json").read_text())["recipe"] == name
    assert (cfg.log_dir / "checkpoint.pt").is_file()
    # Seconds from this (pytest's) process's start: each step of the start-up after the last.
    assert 0 < summary["startup_imports_s"] <= summary["startup_s"] <= summary["first_frame_s"]
    keys = logged(cfg.log_dir)
    assert any(key.startswith("loss/") for key in keys)
    assert any(key.startswith("time/") for key in keys)
    if name != "td_evaluation":
        assert isinstance(summary["eval_return_mean"], float)
        assert "eval/return_mean" in keys
    else:
        assert summary["eval_return_mean"] is None
        assert "eval/mc_max_abs_error" in keys


@pytest.mark.parametrize(
    ("name", "overrides", "message"),
    [
        ("a2c", {"lr": -1.0}, r"--lr must be in \(0, inf\), got -1.0"),
        ("ppo", {"gamma": 1.5}, r"--gamma must be in \[0, 1\], got 1.5"),
        ("ppo", {"minibatch_size": 48}, r"--minibatch-size 48 must divide .* = 64 frames"),
        ("reinforce", {"env": "pong"}, r"--env must be one of maze, .*, got 'pong'"),
        ("a2c", {"env": "maze", "backend": "mujoco"}, r"--backend applies to the cartpole"),
        ("ppo", {"env": "cartpole-balance", "backend": "numpy"}, r"must be one of mujoco, dm_"),
        ("dqn", {"env": "cartpole-balance", "discrete_actions": 0}, r"DQN needs discrete actions"),
        ("dqn", {"batch_size": 2000}, r"--batch-size 2000 cannot exceed --buffer-size 1000"),
        ("q_learning", {"env": "CartPole-v1"}, r"needs the maze's finite state space"),
        ("sarsa", {"alpha": 0.0}, r"--alpha must be in \(0, 1\]"),
        ("td_evaluation", {"start": "top"}, r"--start must be one of nonterminal"),
        ("a2c", {"threads": 0}, r"--threads must be an int >= 1"),
        ("ppo", {"target_kl": 0.0}, r"--target-kl must be in \(0, inf\), got 0.0"),
        ("dqn", {"tau": 0.0}, r"--tau must be in \(0, 1\], got 0.0"),
        ("dqn", {"lr_schedule": "cosine"}, "--lr-schedule must be one of constant, linear"),
        ("dqn", {"lr_cooldown": 1.5}, r"--lr-cooldown must be in \(0, 1\], got 1.5"),
        ("dqn", {"lr_at_goal": 0.0}, r"--lr-at-goal must be in \(0, 1\], got 0.0"),
        ("ppo", {"lr_drop_at": 400.0}, r"--lr-drop-at 400.0 changes nothing with --lr-at-goal"),
        ("q_learning", {"eps_end": 2.0}, r"--eps-end must be in \[0, 1\], got 2.0"),
        ("td_evaluation", {"mc_power": 0.3}, r"--mc-power must be in \(0.5, 1\], got 0.3"),
        ("td_evaluation", {"max_steps": 0}, r"--max-steps must be an int >= 1, got 0"),
        ("ppo", {"final_eval_episodes": 0}, r"--final-eval-episodes must be an int >= 1, got 0"),
        ("ppo", {"reward_scale": 0.0}, r"--reward-scale must be in \(0, inf\), got 0.0"),
        ("a2c", {"reward_scale": -0.1}, r"--reward-scale must be in \(0, inf\), got -0.1"),
        ("a2c", {"init": "xavier"}, "--init must be one of default, orthogonal, got 'xavier'"),
        ("ppo", {"init": "zeros"}, "--init must be one of default, orthogonal, got 'zeros'"),
        ("ppo", {"intrinsic": "icm"}, "--intrinsic must be one of none, rnd, got 'icm'"),
        ("ppo", {"intrinsic_gamma": 1.2}, r"--intrinsic-gamma must be in \[0, 1\], got 1.2"),
        ("a2c", {"eval_every_far": 0}, r"--eval-every-far must be an int >= 1, got 0"),
        ("a2c", {"eval_near": 1.5}, r"--eval-near must be in \[0, 1\], got 1.5"),
        ("a2c", {"hidden": (0,)}, r"--hidden must be positive layer sizes, got \(0,\)"),
        ("template", {"entropy_frames": 0}, r"--entropy-frames must be an int >= 1, got 0"),
    ],
)
def test_bad_options_fail_before_any_work_naming_the_option(name, overrides, message, tmp_path):
    recipe, cfg = tiny_options(name, tmp_path, **overrides)
    with pytest.raises(OptionError, match=message):
        recipe.main(cfg)
    assert not (tmp_path / name).exists()


def test_same_seed_same_metrics(tmp_path):
    """PPO on CartPole-v1 collects in a worker process and evaluates in another: the same
    seed still logs the same numbers (NaN included: no episode had ended at the first log)."""
    runs = []
    for i in range(2):
        recipe, cfg = tiny_options("ppo", tmp_path, env="CartPole-v1", log_dir=tmp_path / f"run{i}")
        recipe.main(cfg)
        config_json = json.loads((cfg.log_dir / "config.json").read_text())
        assert config_json["collector_backend"] == "pipelined"
        metrics = logged(cfg.log_dir).items()
        runs.append({k: repr(v) for k, v in metrics if not k.startswith("time/")})
    assert runs[0] == runs[1]
    assert "loss/policy" in runs[0] and "eval/return_mean" in runs[0]


def test_resume_continues_frames_optimizer_and_log(tmp_path):
    recipe, cfg = tiny_options("a2c", tmp_path, env="CartPole-v1", total_frames=256)
    first = recipe.main(cfg)
    saved = torch.load(cfg.log_dir / "checkpoint.pt", weights_only=True)
    assert saved["frames"] == first["frames"] and saved["state"]["optimizer"]["state"]
    _, more = tiny_options(
        "a2c", tmp_path, env="CartPole-v1", total_frames=512, resume=cfg.log_dir / "checkpoint.pt"
    )
    more.log_dir = None
    second = recipe.main(more)
    assert second["log_dir"] == str(cfg.log_dir)
    assert second["frames"] == 512 and second["updates"] == 2 * first["updates"]
    assert second["wall_time_s"] > first["wall_time_s"]
    frames = [f for f, _ in logged(cfg.log_dir)["train/episode_return"]]
    assert frames == sorted(frames) and frames[0] < 256 < frames[-1]
    resumed = torch.load(cfg.log_dir / "checkpoint.pt", weights_only=True)
    steps = [s["step"].item() for s in resumed["state"]["optimizer"]["state"].values()]
    assert steps == [second["updates"]] * len(steps)


def test_checkpoints_of_another_recipe_or_shape_are_refused(tmp_path):
    recipe, cfg = tiny_options("a2c", tmp_path, env="CartPole-v1")
    recipe.main(cfg)
    checkpoint = cfg.log_dir / "checkpoint.pt"
    ppo, other = tiny_options("ppo", tmp_path, env="CartPole-v1", resume=checkpoint)
    with pytest.raises(OptionError, match="written by recipe 'a2c', not 'ppo'"):
        ppo.main(other)
    _, wider = tiny_options("a2c", tmp_path, env="CartPole-v1", resume=checkpoint, hidden=(32,))
    with pytest.raises(OptionError, match="its networks do not match these options"):
        recipe.main(wider)


def test_a_resume_on_another_env_of_the_same_shapes_is_refused_and_the_run_left_as_it_was(
    tmp_path,
):
    """Swing-up with 3 force levels makes the balance run's networks, the maze with a slip
    its own: each refused, naming what differs, before env.json is rewritten; another backend
    steps the same env and resumes."""
    recipe, cfg = tiny_options("a2c", tmp_path, env="cartpole-balance")
    recipe.main(cfg)
    env_json = (cfg.log_dir / "env.json").read_text()
    _, swingup = tiny_options(
        "a2c", tmp_path, env="cartpole-swingup", discrete_actions=3, resume=cfg.log_dir
    )
    with pytest.raises(
        OptionError,
        match=r"trained on another env \(env_id 'cartpole-balance' there, 'cartpole-swingup' "
        r"here\); resume it with the options it was started with",
    ):
        recipe.main(swingup)
    assert (cfg.log_dir / "env.json").read_text() == env_json
    _, other_backend = tiny_options(
        "a2c",
        tmp_path,
        env="cartpole-balance",
        backend="dm_control",
        total_frames=512,
        resume=cfg.log_dir,
    )
    assert recipe.main(other_backend)["frames"] == 512
    tabular, maze = tiny_options("q_learning", tmp_path)
    tabular.main(maze)
    _, slippery = tiny_options("q_learning", tmp_path, slip=0.3, resume=maze.log_dir)
    with pytest.raises(OptionError, match=r"\(slip 0.0 there, 0.3 here\)"):
        tabular.main(slippery)


def test_bad_log_dir_and_resume_paths_are_one_line_naming_what_is_wrong(tmp_path):
    """--log-dir naming a file, --resume of a run directory without a checkpoint or of nothing,
    and --resume of another env's run: each an OptionError that says what to do; a run
    directory is as good as its checkpoint file."""
    recipe, cfg = tiny_options("a2c", tmp_path, env="CartPole-v1")
    recipe.main(cfg)
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    empty = tmp_path / "empty-run"
    empty.mkdir()
    for overrides, message in [
        ({"log_dir": a_file}, r"--log-dir '.*a-file' is a file; name a directory"),
        ({"resume": empty}, r"--resume '.*empty-run': the run directory holds no checkpoint.pt"),
        ({"resume": tmp_path / "nothing"}, r"--resume '.*nothing': no such file or run direc"),
        (
            {"resume": cfg.log_dir, "env": "cartpole-balance"},
            r"made for CartPole-v1 \(observation 4, 2 actions\), these options make "
            r"cartpole-balance \(observation 5, 3 actions\)",
        ),
    ]:
        _, bad = tiny_options("a2c", tmp_path, **{"env": "CartPole-v1", **overrides})
        with pytest.raises(OptionError, match=message):
            recipe.main(bad)
    _, more = tiny_options("a2c", tmp_path, env="CartPole-v1", total_frames=512, resume=cfg.log_dir)
    more.log_dir = None
    assert recipe.main(more)["frames"] == 512


def test_dqn_prioritized_memmap_run_keeps_transitions_small(tmp_path):
    recipe, cfg = tiny_options(
        "dqn",
        tmp_path,
        env="cartpole-balance",
        prioritized=True,
        buffer_storage="memmap",
        double=True,
        dueling=True,
    )
    summary = recipe.main(cfg)
    assert summary["buffer_bytes_per_transition"] <= 128
    assert any((cfg.log_dir / "replay").rglob("*.memmap"))


def test_memmap_buffer_past_its_capacity_lives_on_disk(tmp_path):
    dqn = load_recipe("dqn")
    import envs

    cfg = dqn.Options(buffer_size=5000, batch_size=64, buffer_storage="memmap")
    buffer = dqn.make_buffer(cfg, tmp_path)
    env = envs.make_env("cartpole-balance", num_envs=64, seed=0, discrete_actions=3)
    rollout = env.rollout(200, break_when_any_done=False)
    buffer.extend(dqn.transitions(rollout))
    assert len(buffer) == 5000
    files = list((tmp_path / "replay").rglob("*.memmap"))
    on_disk = sum(f.stat().st_size for f in files)
    assert on_disk >= 5000 * 53
    latest = dqn.transitions(rollout)[-5000:]
    stored = buffer.storage.get(torch.arange(5000))
    assert set(stored["observation"].view(-1).tolist()) <= set(
        latest["observation"].view(-1).tolist()
    )
    assert buffer.sample()["observation"].shape == (64, 5)


def test_ctrl_c_checkpoints_summarises_and_exits_cleanly(tmp_path, root):
    """Ctrl-C as a terminal sends it, to the whole process group: PPO on CartPole-v1, whose
    collector and evaluation workers are in the group too, stops cleanly and leaves none."""
    log_dir = tmp_path / "stopped"
    command = [
        sys.executable,
        str(root / "recipes" / "ppo.py"),
        "--env",
        "CartPole-v1",
        "--total-frames",
        "100000000",
        "--no-progress",
        "--log-dir",
        str(log_dir),
    ]
    process = spawn(command, cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    deadline = time.monotonic() + 60
    while not (log_dir / "metrics.csv").exists() or (log_dir / "metrics.csv").stat().st_size < 500:
        assert time.monotonic() < deadline, "the run never logged"
        time.sleep(0.2)
    assert len(group_members(process.pid)) >= 4, "no worker beside forkserver and tracker"
    os.killpg(process.pid, signal.SIGINT)
    assert process.wait(timeout=60) == 0
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["frames"] < 100_000_000
    deadline = time.monotonic() + 10
    while group_members(process.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert group_members(process.pid) == []
    saved = torch.load(log_dir / "checkpoint.pt", weights_only=True)
    assert saved["frames"] == summary["frames"]


@pytest.mark.parametrize("name", LEARNING)
def test_help_lists_the_options(name, root, monkeypatch, capsys):
    """``python recipes/NAME.py --help``, run in this process (``runpy``, as ``__main__``) to
    spare a fresh interpreter's imports."""
    script = root / "recipes" / f"{name}.py"
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    with pytest.raises(SystemExit) as exited:
        runpy.run_path(str(script), run_name="__main__")
    assert exited.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--env", "--total-frames", "--seed", "--device", "--resume", "--log-dir"):
        assert flag in out


@pytest.mark.parametrize("checkpoint", ["last", "best"])
def test_a_ppo_run_directory_loads_back_into_actor_and_critic(tmp_path, checkpoint):
    ppo, cfg = tiny_options("ppo", tmp_path, env="cartpole-swingup")
    ppo.main(cfg)
    run = load_run(cfg.log_dir, checkpoint=checkpoint)
    file = "checkpoint.pt" if checkpoint == "last" else "best.pt"
    saved = torch.load(cfg.log_dir / file, weights_only=True)
    assert run.frames == saved["frames"] and run.recipe == "ppo"
    for key, value in run.policy.state_dict().items():
        torch.testing.assert_close(value, saved["state"]["model"][f"actor.{key}"])
    env = run.make_env()
    td = run.critic(run.policy(env.reset()))
    assert td["state_value"].shape == (1, 1) and td["action"].shape == (1,)


def test_dqn_cools_its_learning_rate_down_when_asked(tmp_path):
    dqn, cfg = tiny_options(
        "dqn", tmp_path, env="CartPole-v1", lr_schedule="cooldown", lr_cooldown=0.5
    )
    dqn.main(cfg)
    lrs = logged(cfg.log_dir)["train/lr"]
    early = [v for frames, v in lrs if frames < cfg.total_frames * 0.5]
    late = [v for frames, v in lrs if frames > cfg.total_frames * 0.5]
    assert early and set(early) == {cfg.lr}
    assert late and late == sorted(late, reverse=True) and late[-1] < 0.5 * cfg.lr


def test_ppo_with_random_network_distillation_trains_the_predictor_and_logs_the_bonus(tmp_path):
    ppo, cfg = tiny_options("ppo", tmp_path, env="cartpole-swingup_sparse", intrinsic="rnd")
    summary = ppo.main(cfg)
    keys = logged(cfg.log_dir)
    assert {"loss/rnd", "loss/value_int", "train/intrinsic_reward"} <= set(keys)
    assert all(v > 0 for _, v in keys["train/intrinsic_reward"])
    saved = torch.load(cfg.log_dir / "checkpoint.pt", weights_only=False)
    model = saved["state"]["model"]
    assert model["rnd.returns.count"].item() == summary["frames"]
    assert model["rnd.observations.count"].item() == summary["frames"]
    assert any(key.startswith("critic_int.") for key in model)


def test_ppo_schedules_its_learning_rate_by_env(tmp_path):
    ppo, cfg = tiny_options("ppo", tmp_path / "gym", env="CartPole-v1")
    assert ppo.main(cfg)["lr_schedule"] == "linear"
    lrs = [v for _, v in logged(cfg.log_dir)["train/lr"]]
    assert lrs[0] <= cfg.lr and lrs == sorted(lrs, reverse=True) and lrs[-1] < lrs[0]
    ppo, cfg = tiny_options("ppo", tmp_path / "maze", env="maze")
    assert ppo.main(cfg)["lr_schedule"] == "constant"
    assert {v for _, v in logged(cfg.log_dir)["train/lr"]} == {cfg.lr}
    swingup = with_env_defaults(
        ppo.Options(env="cartpole-swingup", lr=1.0, lr_cooldown=0.4, total_frames=100),
        ppo.ENV_DEFAULTS,
    )
    assert swingup.lr_schedule == "cooldown"
    for frames, expected in ((0, 1.0), (60, 1.0), (70, 0.75), (90, 0.25), (100, 0.0)):
        assert LearningRate.of(swingup)(frames) == pytest.approx(expected)
    constant = ppo.Options(env="cartpole-swingup", lr_schedule="constant")
    assert with_env_defaults(constant, ppo.ENV_DEFAULTS).lr_schedule == "constant"
    match = "--lr-schedule must be one of constant, linear, cooldown, got 'cosine'"
    with pytest.raises(OptionError, match=match):
        ppo.main(ppo.Options(lr_schedule="cosine"))
    with pytest.raises(OptionError, match=r"--lr-cooldown must be in \(0, 1\], got 0.0"):
        ppo.main(ppo.Options(lr_cooldown=0.0))


@pytest.mark.parametrize("name", ["a2c", "a3c", "dqn", "ppo", "reinforce", "template"])
def test_every_recipes_env_defaults_name_its_unset_options_and_resolve_on_every_env(name):
    recipe = load_recipe(name)
    for env_id in envs.ENV_IDS:
        cfg = config.with_env_defaults(recipe.Options(env=env_id), recipe.ENV_DEFAULTS)
        assert isinstance(cfg.total_frames, int) and cfg.total_frames > 0, (name, env_id)
        cfg.check()
    assert "Defaults per env" in config.env_defaults_help(recipe.ENV_DEFAULTS)


def test_env_defaults_take_the_id_over_the_family_and_never_override_an_option_given():
    ppo = load_recipe("ppo")
    defaults = {
        "cartpole": {"total_frames": 7, "action_repeat": 2},
        "cartpole-swingup": {"action_repeat": 4},
    }
    swingup = config.with_env_defaults(ppo.Options(env="cartpole-swingup"), defaults)
    assert (swingup.total_frames, swingup.action_repeat) == (7, 4)
    balance = config.with_env_defaults(ppo.Options(env="cartpole-balance"), defaults)
    assert (balance.total_frames, balance.action_repeat) == (7, 2)
    given = config.with_env_defaults(ppo.Options(env="cartpole-swingup", action_repeat=5), defaults)
    assert given.action_repeat == 5
    maze = config.with_env_defaults(ppo.Options(env="maze"), defaults)
    assert (maze.total_frames, maze.action_repeat) == (None, None)
    assert config.env_defaults_help(defaults).splitlines()[1:] == [
        "  cartpole-*: --total-frames 7, --action-repeat 2",
        "  cartpole-swingup: --action-repeat 4",
    ]
    named = (
        r"ENV_DEFAULTS\['cartpole'\] names 'lr', which is not an option of Options whose default"
    )
    with pytest.raises(
        config.EnvDefaultsError, match=named + r" is None; it may name: .*total_frames"
    ):
        config.with_env_defaults(ppo.Options(), {"cartpole": {"lr": 0.1}})
    with pytest.raises(config.EnvDefaultsError, match="names 'learning_rate', which is not"):
        config.with_env_defaults(ppo.Options(), {"maze": {"learning_rate": 0.1}})


def test_a_recipe_whose_env_defaults_name_a_set_option_fails_in_one_line(tmp_path):
    import subprocess
    import sys

    recipe = tmp_path / "bad_defaults.py"
    recipe.write_text(
        "from dataclasses import dataclass\n"
        "from rlpipe.config import ActorCriticOptions, EnvOptions\n"
        "from rlpipe.harness import parse\n"
        "ENV_DEFAULTS = {'*': {'total_frames': 100, 'gamma': 0.9}}\n"
        "@dataclass\n"
        "class Options(EnvOptions, ActorCriticOptions):\n"
        "    pass\n"
        "cfg = parse(Options, ENV_DEFAULTS, 'A recipe.')\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run(
        [sys.executable, str(recipe)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": root},
    )
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error in the recipe: ENV_DEFAULTS['*'] names 'gamma', which is not an option of Options "
        "whose default is None; it may name: " + done.stderr.split("it may name: ")[1].strip()
    ]
    assert "total_frames" in done.stderr and "Traceback" not in done.stderr


def test_ppo_collects_pipelined_by_default_where_that_was_counted():
    ppo = load_recipe("ppo")

    def backend(**options):
        return config.with_env_defaults(ppo.Options(**options), ppo.ENV_DEFAULTS).collector_backend

    assert backend(env="cartpole-balance") == backend(env="CartPole-v1") == "pipelined"
    assert backend(env="cartpole-swingup") == backend(env="maze") == "process"
    assert backend(env="CartPole-v1", collector_backend="process") == "process"


def _run_out_of_tree(command: list[str], cwd, timeout: float = 120) -> str:
    """``command`` in ``cwd`` (outside the repository), through ``spawn``; its output."""
    import subprocess

    process = spawn(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = process.communicate(timeout=timeout)
    assert process.returncode == 0, out
    return out


def test_the_template_copied_out_of_the_repository_trains_resumes_plays_and_plots(root, tmp_path):
    """recipes/template.py, the README's template, copied to a directory of its own and run
    unchanged: a fresh run, its --resume, and rlpipe's run tools on its run directory."""
    import shutil

    here = tmp_path / "my_project"
    here.mkdir()
    shutil.copy(root / "recipes" / "template.py", here / "one_step_ac.py")
    run_dir = here / "run"
    flags = ["--env", "CartPole-v1", "--eval-every", "512", "--no-progress", "--hidden", "16"]
    first = [sys.executable, "one_step_ac.py", *flags, "--num-envs", "4"]
    _run_out_of_tree([*first, "--total-frames", "1024", "--log-dir", str(run_dir)], here)
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 1024
    _run_out_of_tree([*first, "--total-frames", "2048", "--resume", str(run_dir)], here)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 2048 and summary["algorithm"] == "template"
    assert "train/weight_entropy" in logged(run_dir)
    played = _run_out_of_tree(
        [sys.executable, "-m", "rlpipe.play", str(run_dir), "--out", "episode.png"], here
    )
    assert "template on CartPole-v1" in played and (here / "episode.png").stat().st_size > 0
    _run_out_of_tree(
        [sys.executable, "-m", "rlpipe.plot", str(run_dir), "--out", "curve.png"], here
    )
    assert (here / "curve.png").stat().st_size > 0
    loaded = load_run(run_dir)
    assert loaded.recipe == "template" and loaded.critic is not None and loaded.frames == 2048
