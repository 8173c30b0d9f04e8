"""The tests' process hygiene: a process a test starts (and its children) ends with the test."""

import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import spawn

STARTED: list[int] = []

PARENT_AND_CHILD = """
import subprocess, sys, time
subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"


def test_a_test_that_leaves_a_process_and_its_child_running():
    process = spawn([sys.executable, "-c", PARENT_AND_CHILD])
    deadline = time.time() + 30
    children: list[str] = []
    while not children and time.time() < deadline:
        path = Path(f"/proc/{process.pid}/task/{process.pid}/children")
        children = path.read_text().split() if path.exists() else []
        time.sleep(0.1)
    assert children, "the child never started"
    STARTED.extend([process.pid, int(children[0])])


def test_the_previous_tests_processes_were_ended_by_its_teardown():
    assert len(STARTED) == 2
    deadline = time.time() + 5
    while any(_alive(pid) for pid in STARTED) and time.time() < deadline:
        time.sleep(0.1)
    assert not [pid for pid in STARTED if _alive(pid)]


def test_spawned_processes_get_sigint_at_its_default(tmp_path):
    script = "import signal; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"
    process = spawn([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert process.communicate(timeout=30)[0].strip() == "True"
