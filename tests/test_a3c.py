"""recipes/a3c.py (hogwild workers) and recipes/ga3c.py (collector workers, one learner): a
tiny budget, the shared optimizer, weight versions, faults, resume."""

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from benchmarks._processes import alive, forkserver_pid, group_members, worker_pids
from rlpipe import collectors, config, losses, run_envs
from rlpipe.collectors import factory as _factory  # noqa: F401  (collectors.factory below)
from rlpipe.models import VersionedPolicy
from rlpipe.options import OptionError
from rlpipe.plot import read_metrics
from rlpipe.processes import workers
from rlpipe.schedules import LearningRate
from tests.conftest import (
    force_second_action,
    load_recipe,
    logged,
    logged_values,
    next_batch_of_version,
    start_a3c,
    tiny_settings,
)
from tests.test_recipes import SUMMARY_KEYS

a3c = load_recipe("a3c")
ga3c = load_recipe("ga3c")
RECIPES = {"a3c": a3c, "ga3c": ga3c}
"""A3C's two ways to run workers: each steps the shared weights (a3c), or each only collects
for one learner (ga3c)."""

TINY = tiny_settings("a3c", total_frames=1024, eval_every=512)


TINY_LR = a3c.Options.__dataclass_fields__["lr"].default


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_both_recipes_train_and_summarise(name, tmp_path):
    recipe = RECIPES[name]
    summary = recipe.main(recipe.Options(log_dir=tmp_path, **TINY))
    assert summary["frames"] >= 1024 and summary["updates"] > 0
    assert set(summary) >= SUMMARY_KEYS
    assert summary["final_eval_episodes"] == 4 and summary["goal"] == 950
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["eval_return"] == summary["best_eval_return"]
    assert best["frames"] == summary["best_eval_frames"]
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert 0.0 <= summary["eval_return_mean"] <= 1000.0
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert checkpoint["frames"] == summary["frames"]
    metrics = logged_values(tmp_path)
    assert "eval/return_mean" in metrics and "time/fps" in metrics
    timed = ("time_collect_s", "time_update_s") if name == "a3c" else ("time_update_s",)
    for key in timed:
        assert 0.0 < summary[key] < summary["wall_time_s"], key


def test_hogwild_shares_one_optimizer_and_changes_global_weights(tmp_path):
    summary = a3c.main(a3c.Options(log_dir=tmp_path, **TINY))
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    steps = [float(state["step"]) for state in checkpoint["state"]["optimizer"]]
    updates = summary["updates"]
    assert updates >= 10
    # One step count summed over both workers (per-worker state would hold about updates / 2);
    # lock-free, as the paper's, so two workers' simultaneous increments can lose a count.
    assert all(0.9 * updates <= step <= updates for step in steps), (steps, updates)
    torch.manual_seed(0)
    fresh = a3c.ActorCritic(a3c.make_worker_env(a3c.Options(**TINY), 0), (16,)).state_dict()
    changed = [
        not torch.equal(fresh[k], v)
        for k, v in checkpoint["state"]["model"].items()
        if k != "version"
    ]
    assert all(changed)


def test_collector_workers_receive_new_weights(tmp_path):
    ga3c.main(ga3c.Options(log_dir=tmp_path, **{**TINY, "total_frames": 4096}))
    versions = logged_values(tmp_path)["train/batch_policy_version"]
    assert versions[-1] > versions[0] >= 0 and versions[-1] >= 5


@pytest.mark.parametrize("push", [True, False], ids=["pushed", "shared-memory"])
@pytest.mark.filterwarnings("error::FutureWarning")
def test_new_weights_reach_the_workers_sampler(push):
    """The learner's in-place change reaches the worker with or without update_policy_weights_()
    (ga3c.py relies on it: ``async_collector`` asks TorchRL's SharedMemWeightSyncScheme for
    weights read in place, and no FutureWarning says that a later TorchRL will read them
    otherwise)."""
    import functools

    from rlpipe.collectors.factory import async_collector

    cfg = a3c.Options(**{**TINY, "env": "CartPole-v1"})
    model = a3c.ActorCritic(a3c.make_worker_env(cfg, 0), (16,))
    collector = async_collector(
        [functools.partial(a3c.make_worker_env, cfg, 0)],
        VersionedPolicy(model),
        frames_per_batch=32,
        total_frames=-1,
    )
    try:
        batches = iter(collector)
        assert next(batches)["action"].float().mean() not in (0.0, 1.0)
        force_second_action(model, version=7)
        if push:
            collector.update_policy_weights_()
        batch = next_batch_of_version(batches, 7)
        assert (batch["action"] == 1).all()
    finally:
        collector.shutdown()


def _a2c_loss_by_hand(model, batch, cfg):
    """A3C's loss written out on plain tensors: n-step returns bootstrapped from V(s_{t+1}) at
    the batch's end and at truncations (never after a termination), advantages R - V(s)."""
    critic, actor = model.critic.module, model.actor.module[0].module
    obs, next_obs = batch["observation"], batch["next", "observation"]
    reward = batch["next", "reward"][..., 0] * cfg.reward_scale
    done, terminated = batch["next", "done"][..., 0], batch["next", "terminated"][..., 0]
    with torch.no_grad():
        next_value = critic(next_obs)[..., 0] * (~terminated)
    returns = torch.zeros_like(reward)
    for env in range(reward.shape[0]):
        running = 0.0
        for t in reversed(range(reward.shape[1])):
            cut = bool(done[env, t]) or t == reward.shape[1] - 1
            running = reward[env, t] + cfg.gamma * (next_value[env, t] if cut else running)
            returns[env, t] = running
    value = critic(obs)[..., 0]
    log_probs = torch.log_softmax(actor(obs), -1)
    chosen = log_probs.gather(-1, batch["action"].unsqueeze(-1))[..., 0]
    entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
    advantage = (returns - value).detach()
    return (
        -(chosen * advantage).mean()
        + cfg.value_coef * ((value - returns) ** 2).mean()
        - cfg.entropy_coef * entropy
    )


def test_the_update_is_the_a2c_loss_written_out_and_does_not_accumulate():
    cfg = a3c.Options(**{**TINY, "env": "CartPole-v1"})
    env = a3c.make_worker_env(cfg, 0)
    torch.manual_seed(0)
    model = a3c.ActorCritic(env, (16,))
    with torch.no_grad():
        batch = env.rollout(40, model.actor, break_when_any_done=False)
    assert batch["next", "terminated"].any(), "the batch holds a termination"
    estimator = a3c.NStepEstimator(gamma=cfg.gamma, critic=model.critic)
    params = list(model.parameters())
    loss = losses.a2c(
        model.actor, model.critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef
    )
    out, _ = a3c.gradients(params, batch.clone(), estimator, loss, cfg)
    ours = [p.grad.clone() for p in model.parameters()]
    reference = _a2c_loss_by_hand(model, batch, cfg)
    assert losses.total(out).item() == pytest.approx(reference.item(), rel=1e-5)
    model.zero_grad()
    reference.backward()
    unclipped = torch.cat([p.grad.reshape(-1) for p in model.parameters()])
    scale = min(1.0, cfg.max_grad_norm / (unclipped.norm().item() + 1e-6))
    for g, p in zip(ours, model.parameters(), strict=True):
        torch.testing.assert_close(g, p.grad * scale, rtol=1e-4, atol=1e-6)
    a3c.gradients(params, batch.clone(), estimator, loss, cfg)
    for g, p in zip(ours, model.parameters(), strict=True):
        torch.testing.assert_close(g, p.grad)


def test_linear_schedule_anneals_the_learning_rate_to_zero(tmp_path):
    cfg = a3c.Options(**{**TINY, "lr": 1e-3, "total_frames": 1000, "lr_schedule": "linear"})
    for frames, expected in ((0, 1e-3), (250, 7.5e-4), (1000, 0.0), (1200, 0.0)):
        assert LearningRate.of(cfg)(frames) == pytest.approx(expected)
    constant = a3c.Options(**{**TINY, "lr": 1e-3, "lr_schedule": "constant"})
    assert LearningRate.of(constant)(250) == 1e-3
    a3c.main(a3c.Options(**{**TINY, "lr_schedule": "linear", "log_dir": tmp_path}))
    logged = logged_values(tmp_path)["train/lr"]
    assert (
        logged[0] <= TINY_LR
        and logged == sorted(logged, reverse=True)
        and logged[-1] < 0.5 * TINY_LR
    )


def test_cooldown_holds_the_learning_rate_then_decays_it_over_the_last_part():
    changes = {"lr": 1.0, "total_frames": 100, "lr_schedule": "cooldown", "lr_cooldown": 0.4}
    cfg = a3c.Options(**{**TINY, **changes})
    for frames, expected in ((0, 1.0), (60, 1.0), (70, 0.75), (90, 0.25), (100, 0.0)):
        assert LearningRate.of(cfg)(frames) == pytest.approx(expected)


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_reaching_lr_drop_at_scales_the_learning_rate_by_lr_at_goal(name, tmp_path):
    changes = {"lr": 1.0, "total_frames": 100, "lr_cooldown": 0.4, "lr_at_goal": 0.3}
    cfg = a3c.Options(**{**TINY, **changes})
    cfg = config.with_env_defaults(cfg, a3c.ENV_DEFAULTS)
    for frames, best, expected in ((10, 900.0, 1.0), (10, 950.0, 0.3), (90, 960.0, 0.075)):
        assert LearningRate.of(cfg)(frames, best) == pytest.approx(expected)
    # hogwild's learner counts frames every 0.2 s: a budget of a few polls after the first
    # evaluation, so that some are logged after it however fast the workers are; any
    # evaluation returns more than -1e9
    changes = {
        "lr_schedule": "constant",
        "log_dir": tmp_path,
        "total_frames": 16384,
        "eval_every": 4096,
        "eval_near": 0.0,  # evaluate from the start: tiny runs return far less than half the goal
        "lr_drop_at": -1e9,
    }
    recipe = RECIPES[name]
    summary = recipe.main(recipe.Options(**{**TINY, **changes}))
    rows = logged(tmp_path)
    first_eval = rows["eval/return_mean"][0][0]
    lrs = rows["train/lr"]
    assert summary["frames_to_goal"] is None, "the env's goal (950) is not the lr threshold"
    assert all(lr == TINY_LR for frames, lr in lrs if frames <= first_eval)
    after = [lr for frames, lr in lrs if frames > first_eval]
    assert after and all(lr == pytest.approx(0.3 * TINY_LR) for lr in after)


def test_lr_drop_at_is_its_own_option_not_the_benchmarks_goal(monkeypatch):
    def dropped(cfg, best_return=960.0):
        lr = LearningRate.of(cfg)
        return lr(0, best_return) < lr(0)

    def resolved(**changes):
        return config.with_env_defaults(a3c.Options(**{**TINY, **changes}), a3c.ENV_DEFAULTS)

    monkeypatch.setitem(config.GOALS, "cartpole-balance", 990.0)
    cfg = resolved()
    assert cfg.lr_drop_at == 950.0
    assert dropped(cfg), "960 >= a3c's 950 on cartpole-balance"
    assert not dropped(resolved(lr_drop_at=970.0))
    assert dropped(resolved(lr_drop_at=960.0))
    assert resolved(env="CartPole-v1").lr_drop_at == 475.0
    assert not dropped(resolved(env="maze")), "no threshold on the maze"
    assert not dropped(cfg, -math.inf), "no evaluation yet"


def test_workers_get_distinct_seeds_and_replaced_workers_new_ones():
    cfg = a3c.Options(**TINY)
    seeds = {
        run_envs.env_seed(cfg, "worker", rank, generation)
        for rank in range(4)
        for generation in range(3)
    }
    assert len(seeds) == 12
    assert run_envs.env_seed(cfg, "worker", 1) == cfg.seed + 2000, (
        "the first workers' seeds are unchanged"
    )
    assert run_envs.env_seed(cfg, "eval") == cfg.seed + 10**6
    assert run_envs.env_seed(cfg, "train") == cfg.seed
    with pytest.raises(ValueError, match="role must be train, eval, play or worker, got 'learner'"):
        run_envs.env_seed(cfg, "learner")
    replaced = a3c.make_worker_env(cfg, 0, 1).reset()["observation"]
    assert not torch.equal(replaced, a3c.make_worker_env(cfg, 0).reset()["observation"])
    first = [a3c.make_worker_env(cfg, rank).reset()["observation"] for rank in range(2)]
    assert not torch.equal(first[0], first[1])


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"workers": 0}, r"--workers must be an int >= 1, got 0"),
        ({"gamma": 2.0}, r"--gamma must be in \[0, 1\], got 2.0"),
        ({"lr": -1e-3}, r"--lr must be in \(0, inf\)"),
        ({"env": "maze", "discrete_actions": 3}, r"--discrete-actions applies to the cartpole"),
        ({"env": "CartPole-v1", "backend": "dm_control"}, r"--backend for CartPole-v1 must be"),
        ({"env": "pendulum"}, r"--env must be one of maze, cartpole-balance"),
        ({"total_frames": 0}, r"--total-frames must be an int >= 1"),
        ({"t_max": 0}, r"--t-max must be an int >= 1, got 0"),
        ({"max_restarts": -1}, r"--max-restarts must be >= 0"),
        ({"hidden": (0,)}, r"--hidden must be positive layer sizes"),
        ({"device": "gpu"}, r"--device must be cpu, cuda or cuda:N, got 'gpu'"),
        ({"device": "cuda:0"}, r"--device cuda:0: A3C's learner and workers run on the CPU"),
        ({"resume": Path("/nonexistent/c.pt")}, r"--resume .*/nonexistent/c.pt.: no such file"),
        ({"discrete_actions": 1}, r"--discrete-actions must be 0 or >= 2, got 1"),
        ({"action_repeat": 3}, r"--action-repeat must divide the cart-pole's 1000-step episode"),
        ({"env": "CartPole-v1", "action_repeat": 2}, r"--action-repeat applies to the cartpole"),
        ({"reward_scale": 0.0}, r"--reward-scale must be in \(0, inf\)"),
        ({"init": "kaiming"}, "--init must be one of default, orthogonal, got 'kaiming'"),
        ({"lr_schedule": "cosine"}, r"--lr-schedule must be one of constant, linear, cooldown, "),
        ({"lr_cooldown": 0.0}, r"--lr-cooldown must be in \(0, 1\], got 0.0"),
        ({"lr_at_goal": 1.5}, r"--lr-at-goal must be in \(0, 1\], got 1.5"),
        ({"eps": 0.0}, r"--eps must be in \(0, inf\)"),
        ({"entropy_coef": -0.1}, r"--entropy-coef must be in \[0, inf\)"),
    ],
)
def test_bad_options_are_named(options, message):
    with pytest.raises(OptionError, match=message):
        a3c.main(a3c.Options(**{**TINY, **options}))


def test_foreign_and_corrupt_checkpoints_are_refused(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"recipe": "ppo", "shapes": {}}, foreign)
    with pytest.raises(OptionError, match="written by recipe 'ppo', not 'a3c'"):
        a3c.main(a3c.Options(resume=foreign, **TINY))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(OptionError, match="not a readable checkpoint"):
        a3c.main(a3c.Options(resume=corrupt, **TINY))


def test_resume_continues_frames_and_log(tmp_path):
    first = a3c.main(a3c.Options(log_dir=tmp_path, **TINY))
    rows_before = len((tmp_path / "metrics.csv").read_text().splitlines())
    budget = first["frames"] + 1024  # hogwild's workers can run past a budget between polls
    second = a3c.main(
        a3c.Options(resume=tmp_path / "checkpoint.pt", **{**TINY, "total_frames": budget})
    )
    assert second["frames"] >= budget > first["frames"]
    assert second["updates"] > first["updates"]
    assert len((tmp_path / "metrics.csv").read_text().splitlines()) > rows_before


def _start(tmp_path, name, *args):
    return start_a3c(tmp_path, *args, recipe=name, workers=worker_pids)


def _stop_and_check(process, stop, tmp_path):
    """Send ``stop``; the run must checkpoint, write an interrupted summary and leave no
    process of its own, not even for a moment after its exit: workers, forkserver and resource
    tracker have ended before it."""
    workers = worker_pids(process.pid)
    process.send_signal(stop)
    stdout, stderr = process.communicate(timeout=60)
    left = group_members(process.pid)
    assert not left, f"still running when the learner exited: {left}"
    assert process.returncode == 0 and "summary:" in stdout, stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert (tmp_path / "checkpoint.pt").exists()
    time.sleep(0.5)
    assert not [pid for pid in workers if alive(pid)]
    return stdout, summary


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_a_killed_worker_is_replaced_and_one_past_max_restarts_ends_the_run(name, tmp_path):
    """A SIGKILLed worker is replaced and training goes on; the next death, past
    ``--max-restarts 1``, ends the run with the reason, a checkpoint and no process left (the
    forkserver test below stops a run that has restarted with SIGTERM, as Ctrl-C would)."""
    process = _start(tmp_path, name, "--max-restarts", "1")
    os.kill(worker_pids(process.pid)[0], signal.SIGKILL)
    deadline = time.time() + 90
    restarted_at = None
    while time.time() < deadline:
        metrics = read_metrics(tmp_path)
        if restarted_at is None and "train/worker_restarts" in metrics:
            restarted_at = metrics["train/worker_restarts"][0][0]
        if restarted_at is not None and max(f for f, _, _ in metrics["time/fps"]) > restarted_at:
            break
        time.sleep(0.2)
    assert restarted_at is not None, "the dead worker was not replaced"
    assert max(f for f, _, _ in read_metrics(tmp_path)["time/fps"]) > restarted_at, (
        "no training after"
    )
    workers = worker_pids(process.pid)
    assert len(workers) == 2
    os.kill(workers[0], signal.SIGKILL)
    try:
        stdout, stderr = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError("the run hung after a worker died past --max-restarts") from None
    assert process.returncode != 0
    assert "died (exit code -9)" in stdout  # the first death, replaced
    assert "died" in stderr and "worker" in stderr  # the second, the run's end
    assert (tmp_path / "checkpoint.pt").exists()
    assert not group_members(process.pid), "processes of the run outlived it"


def _trains_after_restart(process, tmp_path, restarts, timeout=120.0):
    """Wait until ``restarts`` restarts are logged and frames are logged after the last one;
    the restart count seen."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        metrics = read_metrics(tmp_path)
        restarts_logged = metrics.get("train/worker_restarts", [])
        if restarts_logged and restarts_logged[-1][2] >= restarts:
            last = restarts_logged[-1][0]
            frames = max(f for f, _, _ in metrics["time/fps"])
            if frames > last + 4096:
                return int(restarts_logged[-1][2])
        assert process.poll() is None, process.communicate()[1]
        time.sleep(0.2)
    raise AssertionError("the run did not train again after its workers were replaced")


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_the_forkserver_killed_and_killed_again_while_restarting_is_survived(name, tmp_path):
    """The forkserver's death, and a new one's while the learner starts workers from it, are
    worker deaths: the workers are replaced from another forkserver and the run goes on. A
    worker is killed too, since hogwild's workers outlive their forkserver. SIGTERM then stops
    the run as Ctrl-C does: a checkpoint, the summary, no process left."""
    process = _start(tmp_path, name, "--max-restarts", "8")
    first, workers = forkserver_pid(process.pid), worker_pids(process.pid)
    assert first is not None and len(workers) == 2
    os.kill(first, signal.SIGKILL)
    with contextlib.suppress(ProcessLookupError):
        os.kill(workers[0], signal.SIGKILL)
    deadline = time.time() + 60
    while time.time() < deadline:
        second = forkserver_pid(process.pid)
        if second not in (None, first):
            os.kill(second, signal.SIGKILL)
            break
        time.sleep(0.005)
    else:
        raise AssertionError("no new forkserver was started")
    restarts = _trains_after_restart(process, tmp_path, restarts=2)
    _, summary = _stop_and_check(process, signal.SIGTERM, tmp_path)
    assert summary["worker_restarts"] >= restarts >= 2


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_nothing_outlives_a_learner_killed_with_sigkill(name, tmp_path):
    """A SIGKILLed learner runs no cleanup: its workers must notice on their own (hogwild: a
    pidfd of the learner; TorchRL's workers: their pipe), and the forkserver and resource
    tracker then end with their last worker."""
    process = _start(tmp_path, name)
    assert len(group_members(process.pid)) >= 4  # learner, 2 workers, forkserver
    process.kill()
    process.wait(timeout=10)
    deadline = time.monotonic() + 5
    while group_members(process.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not group_members(process.pid), "processes of the run outlived its learner by 5 s"


def _failing_start(cause):
    """A MultiAsyncCollector that fails to start once, as TorchRL does when a worker dies
    before it reports ready (RuntimeError from the pipe's EOFError), or with another cause."""
    real, calls = collectors.factory.MultiAsyncCollector, []

    def start(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("Worker 1 failed to initialize") from cause
        return real(*args, **kwargs)

    return start


def test_a_worker_that_dies_while_starting_is_replaced(tmp_path, monkeypatch):
    monkeypatch.setattr(collectors.factory, "MultiAsyncCollector", _failing_start(EOFError()))
    cfg = ga3c.Options(**{**TINY, "max_restarts": 1, "log_dir": tmp_path})
    summary = ga3c.main(cfg)
    assert summary["worker_restarts"] == 1 and summary["frames"] >= TINY["total_frames"]
    failing = _failing_start(ValueError("bad env"))
    monkeypatch.setattr(collectors.factory, "MultiAsyncCollector", failing)
    with pytest.raises(RuntimeError, match="failed to initialize"):
        ga3c.main(dataclasses.replace(cfg, log_dir=tmp_path / "other"))


@pytest.mark.parametrize("logger", ["tensorboard", "wandb", "mlflow"])
def test_a_logger_without_its_package_is_named(logger, monkeypatch):
    monkeypatch.setitem(sys.modules, logger, None)
    with pytest.raises(OptionError, match=f"--logger {logger} needs .* pip install {logger}"):
        a3c.main(a3c.Options(logger=logger, **TINY))


def test_the_watchdog_names_a_worker_whose_process_torchrl_has_closed():
    """TorchRL's own check may find a dead worker first and close its process object; the
    watchdog still reports that worker, its exit code unknown."""
    import multiprocessing

    process = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(0,))
    process.start()
    process.join()
    assert workers.exit_code(process) == 0
    process.close()
    watchdog = workers.Watchdog([process])
    try:
        assert watchdog.check() == "collector worker 0 died (exit code unknown)"
    finally:
        watchdog.stop()
