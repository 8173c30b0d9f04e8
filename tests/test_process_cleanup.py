"""The tests' process hygiene: a process a test starts (and its children) ends with the test."""

import subprocess
import sys
import time

from rlpipe.processes import alive, child_pids
from tests.conftest import spawn

STARTED: list[int] = []

PARENT_AND_CHILD = """
import subprocess, sys, time
subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
time.sleep(600)
"""


def test_a_test_that_leaves_a_process_and_its_child_running():
    process = spawn([sys.executable, "-c", PARENT_AND_CHILD])
    deadline = time.time() + 30
    children: list[int] = []
    while not children and time.time() < deadline:
        children = child_pids(process.pid)
        time.sleep(0.1)
    assert children, "the child never started"
    STARTED.extend([process.pid, children[0]])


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
