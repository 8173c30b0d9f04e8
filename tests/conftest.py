import importlib
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch

from benchmarks._processes import (
    group_members,
    kill_group,
    start_group,
)

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]


def logged(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """A run's metrics.csv as ``{key: [(frames, value), ...]}`` (through ``rlpipe.plot``'s
    reader, the one every test uses)."""
    from rlpipe.plot import read_metrics

    return {k: [(int(f), v) for f, _, v in rows] for k, rows in read_metrics(log_dir).items()}


def logged_values(log_dir: Path) -> dict[str, list[float]]:
    """A run's metrics.csv as ``{key: [value, ...]}``."""
    return {key: [v for _, v in rows] for key, rows in logged(log_dir).items()}


def load_recipe(name: str) -> ModuleType:
    """Import ``recipes/<name>.py`` as ``recipes.<name>``: worker processes started with the
    spawn method can then unpickle the recipe's functions."""
    return importlib.import_module(f"recipes.{name}")


RECIPES = sorted(p.stem for p in (ROOT / "recipes").glob("*.py") if p.stem != "__init__")
"""Every recipe file in recipes/: a new one is picked up by the tests without a list to edit."""

TINY_OPTIONS: dict[str, Any] = {
    "num_envs": 4,
    "t_max": 8,
    "steps_per_env": 16,
    "workers": 2,
    "envs_per_worker": 4,
    "minibatch_size": 32,
    "epochs": 2,
    "learning_starts": 64,
    "batch_size": 32,
    "buffer_size": 1000,
}
"""Small batches, by option name: a recipe with any of these options gets it, for
tiny_options."""

TINY_EXCEPTIONS: dict[str, dict[str, Any]] = {"reinforce": {"num_envs": 2}}
"""Where a recipe's tiny run wants another value: REINFORCE waits for whole episodes."""


def tiny_settings(name: str, **overrides: Any) -> dict[str, Any]:
    """Keyword arguments of recipe ``name``'s options for a run of a few hundred frames: small
    batches (``TINY_OPTIONS``), small networks, few evaluation episodes, no progress bar."""
    fields = load_recipe(name).Options.__dataclass_fields__
    settings = {
        "total_frames": 256,
        "eval_every": 128,
        "eval_episodes": 2,
        "final_eval_episodes": 4,
        "log_every": 64,
        "no_progress": True,
        **{key: value for key, value in TINY_OPTIONS.items() if key in fields},
        **TINY_EXCEPTIONS.get(name, {}),
    }
    if "hidden" in fields:
        settings["hidden"] = (16,)
    return {**settings, **overrides}


def tiny_options(name: str, tmp_path: Path, **overrides: Any) -> tuple[ModuleType, Any]:
    """Recipe ``name`` and its ``tiny_settings`` options, logging to ``tmp_path/name``."""
    recipe = load_recipe(name)
    return recipe, recipe.Options(
        **tiny_settings(name, **{"log_dir": tmp_path / name, **overrides})
    )


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


def force_second_action(model: Any, *, version: int) -> None:
    """Make an A3C ``ActorCritic`` with two actions pick action 1 whatever it sees, and tag its
    weights ``version``: a change a worker's sampler shows as soon as it has the new weights."""
    last = model.actor.module[0].module[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 50.0]))
        model.version.fill_(version)


def next_batch_of_version(batches: Any, version: int, tries: int = 10) -> Any:
    """The first of the next ``tries`` batches that was collected with weights of ``version``
    throughout (a worker may deliver a batch collected before the change first)."""
    for _ in range(tries):
        batch = next(batches)
        if (batch["policy_version"] == version).all():
            return batch
    raise AssertionError(f"none of {tries} batches came from policy version {version}")


LONGEST_FIRST = ("test_notebooks.py", "test_distributed.py", "test_a3c.py")
"""Files whose tests take the longest, run first: ``-n 2 --dist loadgroup`` (pyproject's addopts)
hands out test_distributed.py's tests as one group first (they count the machine's Ray actors,
so they run one at a time), then every other test one by one in collection order, so the two
workers finish together."""


SLOW_FILES = ("test_distributed.py", "test_notebooks.py", "test_learning.py", "test_benchmarks.py")
"""Whole files of the ``slow`` tier: Ray, the notebooks, the learning tier, the benchmarks."""

SLOW_TESTS = (
    "test_a_killed_worker_is_replaced_and_one_past_max_restarts_ends_the_run",
    "test_the_forkserver_killed_and_killed_again_while_restarting_is_survived",
    "test_nothing_outlives_a_learner_killed_with_sigkill",
    "test_a_worker_that_dies_while_starting_is_replaced",
    "test_resume_continues_frames_and_log",
    "test_ctrl_c_checkpoints_summarises_and_exits_cleanly",
    "test_a_tiny_benchmark_writes_its_table_and_json",
    "test_a_tiny_maze_benchmark_reports_the_criteria",
    "test_a_baseline_runs_each_seed_with_the_old_code_and_removes_its_tree",
    "test_command_line_json_and_error",
    "test_video_every_records_the_evaluations_and_the_final_policy",
    "test_play_records_a_tiny_ppo_run_on_the_cart_pole",
    "test_both_recipes_train_and_summarise",
    "test_reaching_lr_drop_at_scales_the_learning_rate_by_lr_at_goal",
    "test_collector_workers_receive_new_weights",
    "test_a_resume_on_another_env_of_the_same_shapes_is_refused_and_the_run_left_as_it_was",
    "test_the_template_copied_out_of_the_repository_trains_resumes_plays_and_plots",
    "test_a_recipe_whose_env_defaults_name_a_set_option_fails_in_one_line",
)
"""Tests of the ``slow`` tier elsewhere: fault runs, Ctrl-C, whole benchmarks and recipes run
as commands. ``python -m pytest -m "not slow"`` leaves them out (a contributor's loop); the
README's command runs them all."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    for item in items:
        if item.path.name in SLOW_FILES or getattr(item, "originalname", "") in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
    items.sort(key=rank)


_GROUPS: list[int] = []
"""Process groups started by the tests (each ``spawn`` starts one, led by its process)."""


def spawn(command: list[str], **kwargs: Any) -> subprocess.Popen:
    """``benchmarks._processes.start_group(command)``, remembered: every test's teardown kills the
    group, whatever the outcome."""
    process = start_group(command, **kwargs)
    _GROUPS.append(process.pid)
    return process


@pytest.fixture(autouse=True)
def _end_started_processes():
    first = len(_GROUPS)
    yield
    for pgid in _GROUPS[first:]:
        kill_group(pgid)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run if a process a test started outlived its test's teardown."""
    time.sleep(0.5)
    left = {pgid: group_members(pgid) for pgid in _GROUPS}
    left = {pgid: pids for pgid, pids in left.items() if pids}
    for pgid in left:
        kill_group(pgid)
    if left:
        print(f"\nprocesses started by tests were still running: {left}")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def start_a3c(
    tmp_path: Path,
    *args: str,
    recipe: str = "a3c",
    workers: Callable[[int], list[int]],
    within: float = 90.0,
) -> subprocess.Popen:
    """``recipes/a3c.py`` (or ``recipe``, ga3c) on a long budget in a subprocess (2 workers of 4
    envs, tiny network, logging to ``tmp_path``), returned once it has logged and
    ``workers(pid)`` lists 2 workers; failed, with what the run printed, after ``within`` s."""
    command = [
        sys.executable,
        str(ROOT / "recipes" / f"{recipe}.py"),
        "--total-frames",
        "100000000",
        "--workers",
        "2",
        "--envs-per-worker",
        "4",
        "--hidden",
        "16",
        "--log-dir",
        str(tmp_path),
        "--no-progress",
        *args,
    ]
    process = spawn(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + within
    while time.time() < deadline and process.poll() is None:
        metrics = tmp_path / "metrics.csv"
        started = metrics.exists() and len(metrics.read_text().splitlines()) > 2
        if started and len(workers(process.pid)) >= 2:
            return process
        time.sleep(0.2)
    ended = process.poll()
    kill_group(process.pid)
    stdout, stderr = process.communicate(timeout=30)
    why = (
        f"ended (exit {ended})" if ended is not None else f"was still starting after {within:.0f} s"
    )
    raise AssertionError(f"the run {why}\nstdout: {stdout[-2000:]}\nstderr: {stderr[-4000:]}")
