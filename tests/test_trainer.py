"""rlpipe.trainer.Trainer: when it evaluates and checkpoints, best.pt, the final evaluation,
resume."""

import errno
import json
import os

import pytest
import torch
from torch import nn

import envs
from rlpipe import checkpoint, config, evaluation, run_envs
from rlpipe import trainer as training
from rlpipe.models import fast_policy, make_policy
from rlpipe.options import OptionError
from rlpipe.plot import read_metrics


def options(tmp_path, kind=config.CommonOptions, **changes):
    fields = dict(
        env="maze",
        total_frames=40,
        eval_every=10,
        checkpoint_every=20,
        eval_episodes=5,
        final_eval_episodes=12,
        log_dir=tmp_path,
        no_progress=True,
    )
    return kind(**{**fields, **changes})


@pytest.fixture
def scripted(monkeypatch):
    """``rlpipe.evaluation.evaluate`` replaced: it returns the next scripted mean and records the
    number of episodes and envs it was asked for."""
    calls = []

    def install(means):
        means = list(means)

        def fake(policy, env, *, max_steps, episodes=None):
            calls.append((episodes, env.batch_size.numel()))
            return means.pop(0), 0.0

        monkeypatch.setattr(evaluation, "evaluate", fake)
        return calls

    return install


def make_trainer(cfg, model=None):
    model = model if model is not None else nn.Linear(2, 2)
    return training.Trainer(
        "test",
        cfg,
        state={"model": model},
        eval_policy=None,
        eval_env=envs.make_env("maze", num_envs=cfg.eval_episodes, seed=1),
    )


def test_evaluates_on_multiples_keeps_the_best_and_evaluates_the_final_policy(tmp_path, scripted):
    calls = scripted([5.0, 9.0, 7.0, 3.0, 4.0])
    model = nn.Linear(2, 2)
    trainer = make_trainer(options(tmp_path), model)
    for _ in range(6):
        trainer.step(training.Collected(6, []), {"loss/x": 1.0}, updates=1)
        if trainer.frames == 24:
            with torch.no_grad():
                model.weight.add_(1.0)
    trainer.step(training.Collected(4, []), {"loss/x": 1.0}, updates=1)
    summary = trainer.finish()
    evals = [(f, v) for f, _, v in read_metrics(tmp_path)["eval/return_mean"]]
    # frames 6, 12, ..., 36, 40: due at 10 (done at 12), then 20 (at 24), 30 (at 30); at 40
    # the budget is spent, and the final evaluation is the one there
    assert evals == [(12, 5.0), (24, 9.0), (30, 7.0), (40, 3.0)]
    assert calls[:3] == [(None, 5)] * 3
    assert calls[3] == (12, 12), "the final evaluation runs 12 episodes on 12 envs at once"
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert (best["frames"], best["eval_return"]) == (24, 9.0)
    last = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert not torch.equal(best["state"]["model"]["weight"], last["state"]["model"]["weight"])
    assert summary["best_eval_return"] == 9.0 and summary["best_eval_frames"] == 24
    assert summary["final_eval_return"] == 3.0 and summary["final_eval_episodes"] == 12
    assert summary["eval_return_mean"] == 3.0
    assert json.loads((tmp_path / "summary.json").read_text()) == summary


def test_an_interrupted_run_reports_no_final_evaluation(tmp_path, scripted):
    scripted([5.0])
    trainer = make_trainer(options(tmp_path))
    with trainer:
        trainer.step(training.Collected(12, []))
        raise KeyboardInterrupt
    summary = trainer.finish()
    assert summary["interrupted"] is True
    assert summary["final_eval_return"] is None and summary["best_eval_return"] == 5.0


def test_a_failed_checkpoint_write_keeps_the_previous_file_and_warns_once(
    tmp_path, scripted, monkeypatch, capsys
):
    scripted([1.0, 2.0, 3.0])
    trainer = make_trainer(options(tmp_path, eval_every=1000))
    trainer.step(training.Collected(20, []))
    before = (tmp_path / "checkpoint.pt").read_bytes()

    def full_disk(obj, handle, *args, **kwargs):
        handle.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    trainer.step(training.Collected(20, []))
    trainer.save()
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))
    assert capsys.readouterr().err.count("could not write") == 1


def test_a_checkpoint_reaches_the_disk_before_its_rename_and_the_rename_after(
    tmp_path, monkeypatch
):
    """The order that survives a power loss: the data fsynced, then the rename, then the
    directory fsynced (an fsync of a descriptor whose file is the temporary one, before the
    rename; then one of the directory)."""
    events = []
    real_fsync, real_replace = checkpoint.os.fsync, checkpoint.os.replace

    def fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}")
        events.append(("fsync", os.path.basename(target), os.path.getsize(target)))
        real_fsync(fd)

    def replace(source, destination):
        events.append(("rename", os.path.basename(source), os.path.basename(destination)))
        real_replace(source, destination)

    monkeypatch.setattr(checkpoint.os, "fsync", fsync)
    monkeypatch.setattr(checkpoint.os, "replace", replace)
    checkpoint.save_checkpoint(tmp_path / "checkpoint.pt", {"weights": torch.ones(1000)})
    fsync_file, rename, fsync_dir = events
    assert fsync_file[:2] == ("fsync", "checkpoint.pt.tmp") and fsync_file[2] > 4000
    assert rename == ("rename", "checkpoint.pt.tmp", "checkpoint.pt")
    assert fsync_dir[:2] == ("fsync", tmp_path.name)
    assert torch.load(tmp_path / "checkpoint.pt")["weights"].sum() == 1000


def test_resume_restores_counters_best_and_goal(tmp_path, scripted, monkeypatch):
    monkeypatch.setitem(config.GOALS, "maze", 7.0)
    scripted([5.0, 8.0, 8.0])
    first = make_trainer(options(tmp_path, total_frames=30))
    first.step(training.Collected(12, []))
    assert first.evaluations.goal_frames is None
    first.step(training.Collected(12, []))
    assert first.evaluations.goal_frames == 24 and first.evaluations.time_to_goal is not None
    first.save()
    path = tmp_path / "checkpoint.pt"
    resumed = make_trainer(options(tmp_path, resume=path))
    assert (resumed.frames, resumed.best_return, resumed.evaluations.best_frames) == (24, 8.0, 24)
    assert (resumed.evaluations.goal_frames, resumed.evaluations.time_to_goal) == (
        24,
        first.evaluations.time_to_goal,
    )


def test_evaluate_repeats_rollouts_until_it_has_the_episodes():
    env = envs.make_env("maze", num_envs=3, seed=0, max_steps=100, start=(1, 1))
    right_then_up = _Constant(3)
    mean, std = evaluation.evaluate(right_then_up, env, max_steps=100, episodes=7)
    # from (1,1) "right" goes (2,1), (3,1), (4,1) and stays there: never a terminal cell,
    # so each of the 7 episodes runs the 100 steps at -1 each
    assert (mean, std) == (-100.0, 0.0)


class _Constant(nn.Module):
    def __init__(self, action):
        super().__init__()
        self.action = action

    def forward(self, td):
        td.set("action", torch.full(td.batch_size, self.action, dtype=torch.int64))
        return td


def test_a_truncated_checkpoint_is_one_clear_error(tmp_path, scripted):
    scripted([1.0])
    trainer = make_trainer(options(tmp_path))
    trainer.save()
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(OptionError) as error:
        make_trainer(options(tmp_path, resume=path))
    message = str(error.value)
    assert (
        message
        == f"--resume {path}: not a readable checkpoint (truncated, or not written by rlpipe)"
    )
    assert "weights_only" not in message


def test_a_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, scripted):
    scripted([1.0])
    model = nn.Linear(2, 2)
    trainer = make_trainer(options(tmp_path, eval_every=1000, checkpoint_every=10), model)
    trainer.step(training.Collected(10, []), {"loss/value": 0.5})
    good = (tmp_path / "checkpoint.pt").read_bytes()
    with torch.no_grad():
        model.weight.fill_(float("nan"))
    with pytest.raises(training.NonFiniteError, match="loss/value is nan at frame 20"), trainer:
        trainer.step(training.Collected(10, []), {"loss/value": float("nan")})
    assert (tmp_path / "checkpoint.pt").read_bytes() == good
    with pytest.raises(training.NonFiniteError, match=r"parameter model\.weight is not finite"):
        trainer.save()
    assert (tmp_path / "checkpoint.pt").read_bytes() == good


def _perturbed_run(directory, *, background):
    """A Trainer over CartPole-v1 whose policy's weights move by a seeded random step after
    every 5 frames, evaluated every 10 frames in this process or in its ``EvalWorker``."""
    cfg = options(
        directory, config.EnvOptions, env="CartPole-v1", eval_episodes=3, final_eval_episodes=4
    )
    torch.manual_seed(0)
    actor = make_policy(run_envs.make_eval_env(cfg, 1), hidden=(8,))
    trainer = training.Trainer(
        "test",
        cfg,
        state={"model": actor},
        eval_policy=fast_policy(actor),
        eval_env=run_envs.make_eval_env(cfg, cfg.eval_episodes),
        background_eval=background,
    )
    steps = torch.Generator().manual_seed(1)
    with trainer:
        for _ in range(8):
            trainer.step(training.Collected(5, []), {"loss/x": 1.0}, updates=1)
            if trainer.evaluations.worker is not None:
                process = trainer.evaluations.worker.process
            with torch.no_grad():
                for parameter in actor.parameters():
                    parameter.add_(torch.randn(parameter.shape, generator=steps))
    summary = trainer.finish()
    evals = [(f, v) for f, _, v in read_metrics(directory)["eval/return_mean"]]
    best = torch.load(directory / "best.pt", weights_only=True)
    return evals, best, summary, process if background else None


def test_background_evaluations_log_what_evaluations_in_this_process_log(tmp_path):
    """The same returns at the same frames, and the same best.pt: the weights of the frames
    it was evaluated at, not those of when its result came back; its process ends with the
    with block."""
    here, best_here, summary_here, _ = _perturbed_run(tmp_path / "here", background=False)
    there, best_there, summary_there, process = _perturbed_run(tmp_path / "bg", background=True)
    assert [f for f, _ in here] == [10, 20, 30, 40], "at 40, the final evaluation alone"
    assert len({v for _, v in here}) > 2, "the weights' moves never changed a return"
    assert there == here
    assert best_there["frames"] == best_here["frames"] == summary_here["best_eval_frames"]
    for key, value in best_here["state"]["model"].items():
        assert torch.equal(best_there["state"]["model"][key], value), key
    assert summary_there["best_eval_return"] == summary_here["best_eval_return"]
    assert summary_there["time_to_goal_s"] is None
    assert process.exitcode is not None


def test_an_error_before_the_first_frame_shows_its_traceback_and_no_resume_advice(
    tmp_path, monkeypatch, capsys
):
    """An error of the recipe's own code before anything was trained: its traceback, a
    summary.json with the error, no checkpoint and no advice to --resume."""
    from rlpipe import harness
    from tests.conftest import load_recipe

    a2c = load_recipe("a2c")

    def broken(out):
        raise AttributeError("'Options' object has no attribute 'collector_backend'")

    monkeypatch.setattr(a2c.losses, "metrics", broken)
    monkeypatch.setattr(
        "sys.argv",
        [
            "a2c.py",
            "--env",
            "CartPole-v1",
            "--log-dir",
            str(tmp_path),
            "--total-frames",
            "2048",
            "--no-progress",
        ],
    )
    with pytest.raises(SystemExit) as stopped:
        harness.cli(a2c.main, a2c.Options, a2c.ENV_DEFAULTS, a2c.__doc__)
    assert stopped.value.code == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "def broken" not in err
    assert "in broken" in err and "--resume" not in err
    assert "collector_backend" in json.loads((tmp_path / "summary.json").read_text())["error"]
    assert not (tmp_path / "checkpoint.pt").exists()


def test_an_unexpected_error_leaves_a_checkpoint_a_summary_and_one_line(
    tmp_path, monkeypatch, capsys
):
    """Any exception out of a run's loop: checkpoint, summary.json with the error, the
    traceback in the run directory, one line on stderr, a nonzero exit; --resume RUN_DIR goes
    on from the checkpoint."""
    from rlpipe import harness
    from tests.conftest import load_recipe, tiny_settings

    a2c = load_recipe("a2c")
    real, calls = a2c.losses.metrics, []

    def failing(out):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(out)

    monkeypatch.setattr(a2c.losses, "metrics", failing)
    settings = tiny_settings("a2c", env="CartPole-v1", total_frames=2048, log_dir=tmp_path)
    argv = ["a2c.py"]
    for name, value in settings.items():
        flag = "--" + name.replace("_", "-")
        if value is True:
            argv.append(flag)
        else:
            argv += [flag, *(map(str, value) if isinstance(value, tuple) else [str(value)])]
    monkeypatch.setattr("sys.argv", argv)
    with pytest.raises(SystemExit) as stopped:
        harness.cli(a2c.main, a2c.Options, a2c.ENV_DEFAULTS, a2c.__doc__)
    assert stopped.value.code == 1
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "OSError" in lines[0] and "--resume" in lines[0], lines
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "No space left on device" in summary["error"] and summary["frames"] == 64
    assert "OSError" in (tmp_path / "traceback.txt").read_text()
    monkeypatch.setattr(a2c.losses, "metrics", real)
    resumed = a2c.main(a2c.Options(**{**settings, "resume": tmp_path, "log_dir": None}))
    assert resumed["frames"] >= 2048 and "error" not in resumed


def test_evaluations_are_sparse_far_from_the_goal_and_dense_near_it(
    tmp_path, scripted, monkeypatch
):
    """--eval-every-far before the training return reaches --eval-near of the goal and after
    an evaluation reached it; --eval-every in between, at least half of it after the last; none
    periodic once the budget is spent."""
    monkeypatch.setitem(config.GOALS, "maze", 10.0)
    calls = scripted([1.0, 4.0, 12.0, 12.5, 13.0, 13.5])
    cfg = options(tmp_path, total_frames=400, eval_every=40, eval_every_far=100, eval_near=0.5)
    trainer = make_trainer(cfg)
    assert trainer.evaluations.every() == 100, "no training return yet: far"
    for frames in range(10, 401, 10):
        trainer.last_return = 2.0 if frames < 150 else 6.0
        trainer.step(training.Collected(10, []))
    evals = [int(f) for f, _, _ in read_metrics(tmp_path)["eval/return_mean"]]
    # far (every 100) while the training return is 2 < 5; near from 150 on, at once; not at
    # 160 (10 frames after it), at 200; it returns 12 >= 10, far again: 300; at 400 the budget
    # is spent (the final evaluation, which finish() runs, is the one there)
    assert evals == [100, 150, 200, 300], evals
    assert trainer.evaluations.goal_frames == 200
    assert len(calls) == 4
    assert trainer.evaluations.every(6.0) == 100


def test_the_final_evaluation_steps_its_cart_poles_on_the_cpus_with_the_same_returns(
    tmp_path, monkeypatch
):
    """One MuJoCo thread per ``ENVS_PER_THREAD`` envs, up to the CPUs this process may use;
    envs without a threads option (the maze) and the dm_control backend are built as before."""
    monkeypatch.setattr(evaluation.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert [evaluation.final_threads(n) for n in (1, 8, 16, 20, 100)] == [1, 1, 2, 2, 3]
    monkeypatch.setattr(evaluation.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert evaluation.final_threads(100) == 1
    cfg = config.EnvOptions(env="cartpole-balance", discrete_actions=3, action_repeat=2)
    torch.manual_seed(0)
    one = run_envs.make_eval_env(cfg, 16)
    two = run_envs.make_eval_env(cfg, 16, threads=2)
    assert (one.base_env._batch.nthread, two.base_env._batch.nthread) == (1, 2)
    policy = fast_policy(make_policy(one, hidden=(8,)))
    returns = [evaluation.evaluate(policy, env, max_steps=50) for env in (one, two)]
    assert returns[0] == returns[1] and returns[0][1] > 0
    maze = config.MazeOptions(env="maze")
    assert run_envs.make_eval_env(maze, 3, threads=2).batch_size == (3,)
    dm = config.EnvOptions(env="cartpole-balance", backend="dm_control")
    assert run_envs.make_eval_env(dm, 2, threads=2).batch_size == (2,)
