"""rlpipe.workerserver starts the workers' forkserver without importing torch."""

import subprocess
import sys

CHECK = """
import os, sys
from pathlib import Path
import rlpipe.workerserver as server
assert "torch" not in sys.modules, "importing rlpipe.workerserver imported torch"
server.start_worker_server()
assert "torch" not in sys.modules, "starting the server imported torch in this process"
children = [
    stat.parent for stat in Path("/proc").glob("[0-9]*/stat")
    if stat.read_text().rsplit(")", 1)[1].split()[1] == str(os.getpid())
]
servers = [c for c in children if b"forkserver" in (c / "cmdline").read_bytes()]
print(len(servers))
import multiprocessing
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
