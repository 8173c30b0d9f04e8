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

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]


def load_recipe(name: str) -> ModuleType:
    """Import ``recipes/<name>.py`` as ``recipes.<name>``: worker processes started with the
    spawn method can then unpickle the recipe's functions."""
    return importlib.import_module(f"recipes.{name}")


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


def start_a3c(tmp_path: Path, *args: str, workers: Callable[[int], list[int]]) -> subprocess.Popen:
    """``recipes/a3c.py`` on a long budget in a subprocess (2 workers of 4 envs, tiny network,
    logging to ``tmp_path``), returned once it has logged and ``workers(pid)`` lists 2 workers."""
    command = [
        sys.executable,
        str(ROOT / "recipes" / "a3c.py"),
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
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    while time.time() < deadline:
        metrics = tmp_path / "metrics.csv"
        started = metrics.exists() and len(metrics.read_text().splitlines()) > 2
        if started and len(workers(process.pid)) >= 2:
            return process
        time.sleep(0.2)
    process.kill()
    raise AssertionError("the run did not start training within 90 s")
