"""The tests' process hygiene: a process a test starts (and its children) ends with the test."""

import subprocess
import sys
import time

import pytest

from benchmarks._processes import alive, child_pids
from tests.conftest import spawn

STARTED: list[int] = []

PARENT_AND_CHILD = """
import subprocess, sys, time
subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
time.sleep(600)
"""


# The second test checks what the first left: both run in one pytest worker, in this order.
@pytest.mark.xdist_group("leftover")
def test_a_test_that_leaves_a_process_and_its_child_running():
    process = spawn([sys.executable, "-c", PARENT_AND_CHILD])
    deadline = time.time() + 30
    children: list[int] = []
    while not children and time.time() < deadline:
        children = child_pids(process.pid)
        time.sleep(0.1)
    assert children, "the child never started"
    STARTED.extend([process.pid, children[0]])


@pytest.mark.xdist_group("leftover")
def test_the_previous_tests_processes_were_ended_by_its_teardown():
    assert len(STARTED) == 2
    deadline = time.time() + 5
    while any(alive(pid) for pid in STARTED) and time.time() < deadline:
        time.sleep(0.1)
    assert not [pid for pid in STARTED if alive(pid)]


def test_spawned_processes_get_sigint_at_its_default(tmp_path):
    script = "import signal; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"
    process = spawn([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert process.communicate(timeout=30)[0].strip() == "True"


CRASH_HOLDING_A_QUEUE = """
import multiprocessing
from dataclasses import dataclass
from rlpipe.options import parse, run

class Holder:
    def __init__(self):
        self.cycle, self.queue = self, multiprocessing.Queue()

    def __del__(self):
        self.queue.put("stop")  # as TorchRL 0.14.1's weight-sync schemes do

@dataclass
class Options:
    x: int = 0

def main(cfg):
    holder = Holder()
    raise ValueError("boom")

run(main, parse(Options))
"""


def test_a_crashed_recipe_exits_even_when_its_garbage_starts_threads_when_finalised():
    """A recipe that fails with an unexpected error prints it and exits with status 1; what the
    error kept alive is finalised before the interpreter's exit, where a ``__del__`` that puts
    on a multiprocessing queue (it starts a feeder thread) would wait for ever."""
    process = spawn(
        [sys.executable, "-c", CRASH_HOLDING_A_QUEUE], stderr=subprocess.PIPE, text=True
    )
    try:
        _, stderr = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        raise AssertionError("the crashed process hung at exit") from None
    assert process.returncode == 1
    assert "ValueError: boom" in stderr
