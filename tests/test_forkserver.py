"""rlpipe.processes.forkserver: the workers' forkserver is a fork of the learner, made after its
imports; importing the module imports no torch, so a recipe reads its options first."""

import os
import subprocess
import sys

from tests.conftest import ROOT

CHECK = """
import importlib, os, sys
import rlpipe.processes.forkserver as server
from benchmarks._processes import forkserver_pid
assert "torch" not in sys.modules, "importing rlpipe.processes.forkserver imported torch"
for module in server.WORKER_PRELOAD:  # a recipe's imports
    importlib.import_module(module)
print("buffered before the fork", end=" ")  # stdout is a pipe: this stays in the buffer
server.fork_worker_server()
assert forkserver_pid(os.getpid()) is not None, "no forkserver among this process's children"
ctx = server.worker_context()
worker = ctx.Process(target=print, args=("worker ran",))
worker.start()
worker.join()
print(worker.exitcode)
"""


def _run(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a new interpreter whose stdout, a pipe, is buffered, as a user's is."""
    environment = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=environment,
        timeout=120,
    )


def test_the_forkserver_is_forked_after_the_imports_and_forks_a_worker():
    result = _run(CHECK)
    assert result.returncode == 0, result.stderr
    # The worker ran, and what this process had buffered before the fork is written once.
    assert result.stdout == "buffered before the fork worker ran\n0\n", result.stdout


def test_the_forkserver_is_not_forked_from_a_process_with_threads():
    code = """
import threading
import rlpipe.processes.forkserver as server
stop = threading.Event()
threading.Thread(target=stop.wait, daemon=True).start()
try:
    server.fork_worker_server()
except RuntimeError as error:
    print(error)
stop.set()
"""
    result = _run(code)
    assert result.returncode == 0, result.stderr
    assert "must run before this process starts a thread (it has 2)" in result.stdout


def test_the_forkserver_is_not_forked_from_a_process_that_has_used_cuda():
    # No GPU here: CUDA's state is what torch reports, as it would be after a first CUDA call.
    code = """
import torch
import rlpipe.processes.forkserver as server
torch.cuda.is_initialized = lambda: True
try:
    server.fork_worker_server()
except RuntimeError as error:
    print(error)
"""
    result = _run(code)
    assert result.returncode == 0, result.stderr
    assert "must run before this process uses CUDA" in result.stdout
