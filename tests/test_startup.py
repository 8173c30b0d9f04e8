"""What runs before a recipe's first frame: options answered before torch is imported, the
clock the start-up is timed by, and a forkserver forked from the learner with its imports done."""

import os
import shlex
import subprocess
import sys
import textwrap

import pytest

import envs
from tests.conftest import ROOT

NO_TORCH = 'raise ImportError("torch was imported")\n'


def _without_torch(tmp_path, *args):
    """Run ``args`` with a ``torch`` that fails to import first on the path."""
    (tmp_path / "torch").mkdir(exist_ok=True)
    (tmp_path / "torch" / "__init__.py").write_text(NO_TORCH)
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    return subprocess.run(
        [sys.executable, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=environment,
        timeout=60,
    )


def test_the_fake_torch_fails_an_import_of_torch(tmp_path):
    result = _without_torch(tmp_path, "-c", "import torch")
    assert result.returncode == 1 and "torch was imported" in result.stderr


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--lr", "-1"], "error: --lr must be in (0, inf), got -1.0"),
        (["--env", "nope"], "error: --env must be one of maze, cartpole-balance"),
        (["--device", "gpu"], "error: --device must be cpu, cuda or cuda:N, got 'gpu'"),
        (["--action-repeat", "3"], "error: --action-repeat must divide the cart-pole's 1000"),
        (["--backend", "numpy"], "error: --backend for cartpole-balance must be one of mujoco"),
    ],
)
def test_a3c_refuses_a_bad_option_before_torch_is_imported(tmp_path, options, message):
    result = _without_torch(tmp_path, "recipes/a3c.py", *options)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith(message) and "torch was imported" not in result.stderr


def test_a3c_help_answers_before_torch_is_imported(tmp_path):
    result = _without_torch(tmp_path, "recipes/a3c.py", "--help")
    assert result.returncode == 0, result.stderr
    assert "--envs-per-worker" in result.stdout and "Defaults per env" in result.stdout


BAD_OPTION = {
    **{
        name: (["--total-frames", "0"], "error: --total-frames must be an int >= 1, got 0")
        for name in ("a2c", "ppo", "dqn", "reinforce", "q_learning", "sarsa", "td_evaluation")
    },
    "value_iteration": (["--slip", "2"], "error: --slip must be in [0, 1], got 2.0"),
}
"""Every recipe but a3c.py (above) and ga3c.py (whose options are A3C's, imported with its
module): an option that its check refuses."""


@pytest.mark.parametrize("recipe", sorted(BAD_OPTION))
def test_every_recipe_answers_help_and_a_bad_option_before_torch_is_imported(tmp_path, recipe):
    shown = _without_torch(tmp_path, f"recipes/{recipe}.py", "--help")
    assert shown.returncode == 0 and "--" in shown.stdout, shown.stderr
    options, message = BAD_OPTION[recipe]
    refused = _without_torch(tmp_path, f"recipes/{recipe}.py", *options)
    assert refused.returncode == 2 and refused.stderr.startswith(message), refused.stderr


def test_importing_envs_imports_no_torch_and_registers_the_gymnasium_ids(tmp_path):
    check = "import envs, gymnasium; print(envs.GYM_ID in gymnasium.registry, envs.ENV_IDS)"
    result = _without_torch(tmp_path, "-c", check)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("True ('maze', 'cartpole-balance'")


def test_every_env_record_has_a_builder_and_make_env_follows_the_records():
    from envs import _make

    assert tuple(_make._BUILDERS) == envs.ENV_IDS
    with pytest.raises(ValueError, match="unknown env id 'nope'; known ids: maze, cartpole"):
        envs.make_env("nope")
    with pytest.raises(ValueError, match="accepted: backend, threads, discrete_actions"):
        envs.make_env("cartpole-balance", slip=0.1)
    assert envs.env_record("cartpole-swingup").discrete_actions == 5
    assert {k: r.goal for k, r in envs.ENVS.items() if r.goal is not None} == envs.GOALS


def test_a_shell_that_worked_before_it_became_python_is_not_counted():
    """``bash -c "a && python ..."`` runs Python in the shell's own process: the kernel's start
    is the shell's, so the clock starts at its import there."""
    code = "from rlpipe.clock import since_start; print(since_start())"
    command = f"sleep 6 && exec {shlex.quote(sys.executable)} -c {shlex.quote(code)}"
    result = subprocess.run(
        ["bash", "-c", command], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert float(result.stdout) < 5


def test_the_clock_counts_from_the_process_start_not_from_its_import():
    code = "import time\ntime.sleep(0.5)\nfrom rlpipe.clock import since_start\n"
    code += "print(since_start())"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert 0.5 <= float(result.stdout) < 30


SCRIPT = """
import os, sys
sys.path.insert(0, {data!r})
import loaded_once  # records the pid of each process that imports it

def report(path):
    with open(path, "a") as out:
        out.write(f"worker {{os.getpid()}}\\n")

if __name__ == "__main__":
    from rlpipe.processes.forkserver import fork_worker_server, worker_context

    fork_worker_server()
    worker = worker_context().Process(target=report, args=({log!r},))
    worker.start()
    worker.join()
    print(worker.exitcode, os.getpid())
"""


def test_the_script_and_its_imports_are_loaded_once_in_the_learner_and_not_in_a_worker(tmp_path):
    log = tmp_path / "imports.log"
    data = tmp_path / "data"
    data.mkdir()
    opened = f"import os\nwith open({str(log)!r}, 'a') as out:\n"
    (data / "loaded_once.py").write_text(opened + "    out.write(f'import {os.getpid()}\\n')\n")
    script = tmp_path / "script.py"
    script.write_text(textwrap.dedent(SCRIPT.format(data=str(data), log=str(log))))
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert result.returncode == 0, result.stderr
    exit_code, learner = result.stdout.split()
    rows = [line.split() for line in log.read_text().splitlines()]
    importers = [int(pid) for kind, pid in rows if kind == "import"]
    workers = [int(pid) for kind, pid in rows if kind == "worker"]
    assert exit_code == "0" and len(workers) == 1
    # In the learner only: the forkserver is a fork of it, and the worker one of the server.
    assert importers == [int(learner)] and workers[0] != int(learner)


def test_an_env_without_a_default_budget_is_named_not_reported_as_a_bad_value():
    from recipes import a2c
    from rlpipe.harness import resolve
    from rlpipe.options import OptionError

    with pytest.raises(OptionError, match="ENV_DEFAULTS give no budget for --env CartPole-v1"):
        resolve(a2c.Options(env="CartPole-v1"), {})


FROZEN_BY_RUN = """
import gc, sys
from dataclasses import dataclass
from rlpipe.options import parse, run
import tests.conftest  # a module imported before the run, as a recipe imports torch

@dataclass
class Options:
    x: int = 0

def main(cfg):
    survivor = []
    survivor.append(survivor)  # a cycle the run makes: the collector still frees it
    del survivor
    print(gc.get_freeze_count() > 0, gc.collect() >= 1)

run(main, parse(Options))
"""


def test_a_programs_run_freezes_what_its_imports_made_and_collects_what_it_makes():
    """``run`` of the script's own ``main`` moves the import graph out of the collector's reach,
    so the interpreter's exit does not walk it (``benchmarks/seeds.py``'s "summary to exit")."""
    result = subprocess.run(
        [sys.executable, "-c", FROZEN_BY_RUN],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["True", "True"]


def test_run_called_by_a_test_or_notebook_leaves_its_collector_as_it_was():
    import gc

    from rlpipe.options import run

    frozen = gc.get_freeze_count()
    seen = []
    run(lambda cfg: seen.append(gc.get_freeze_count()), None)
    assert seen == [frozen] and gc.get_freeze_count() == frozen


WORKER_SEES_A_FROZEN_HEAP = """
import gc
from rlpipe.processes.forkserver import fork_worker_server, worker_context

def report(queue):
    queue.put(gc.get_freeze_count())

if __name__ == "__main__":
    before = gc.get_freeze_count()
    fork_worker_server()
    context = worker_context()
    queue = context.SimpleQueue()
    worker = context.Process(target=report, args=(queue,))
    worker.start()
    worker.join()
    print(before, queue.get() > 0, worker.exitcode)
"""


def test_a_worker_starts_with_the_learners_imports_frozen(tmp_path):
    """``fork_worker_server`` freezes the learner's imports before it forks: a collection in a
    worker then writes to none of the pages it shares with the learner."""
    script = tmp_path / "learner.py"
    script.write_text(WORKER_SEES_A_FROZEN_HEAP)
    environment = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=environment,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["0", "True", "0"]
