"""rlpipe.processes.forkserver starts the workers' forkserver without importing torch."""

import subprocess
import sys

CHECK = """
import os, sys
from pathlib import Path
import rlpipe.processes.forkserver as server
from benchmarks._processes import child_pids
assert "torch" not in sys.modules, "importing rlpipe.processes.forkserver imported torch"
server.start_worker_server()
assert "torch" not in sys.modules, "starting the server imported torch in this process"
import time
deadline = time.monotonic() + 10  # the child shows the parent's command line until its exec
while True:
    cmdlines = [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in child_pids(os.getpid())]
    servers = sum(b"forkserver" in cmdline for cmdline in cmdlines)
    if servers or time.monotonic() > deadline:
        break
    time.sleep(0.05)
print(servers)
ctx = server.worker_context()
worker = ctx.Process(target=print, args=("worker ran",))
worker.start()
worker.join()
print(worker.exitcode)
"""


def test_the_forkserver_starts_before_torch_is_imported_and_forks_a_worker():
    result = subprocess.run(
        [sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    servers, ran, exit_code = result.stdout.split("\n")[:3]
    assert servers == "1" and ran == "worker ran" and exit_code == "0", result.stdout
