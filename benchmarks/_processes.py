"""A run's processes as Linux's ``/proc`` shows them: its workers, the members of a process
group, whether one is alive; and starting a command in a group of its own, with SIGINT at its
default. The tests and ``benchmarks/faults.py`` use these to kill workers and to check that
nothing is left running."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from pathlib import Path
from typing import Any


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_group(command: list[str], **kwargs: Any) -> subprocess.Popen[Any]:
    """``subprocess.Popen(command)`` as the leader of a new process group, with SIGINT at its
    default: a shell that starts a program in the background leaves SIGINT ignored, and Python
    then installs no KeyboardInterrupt handler, so Ctrl-C (or a SIGINT) would do nothing."""
    return subprocess.Popen(command, start_new_session=True, preexec_fn=_default_sigint, **kwargs)


def kill_group(pgid: int) -> None:
    """SIGKILL every process of group ``pgid`` (nothing if it has none left)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


def group_members(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid``."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            members.append(int(stat.parent.name))
    return members


def child_pids(pid: int) -> list[int]:
    """The direct children of process ``pid`` (none once it has ended)."""
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (FileNotFoundError, ProcessLookupError):
        return []


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def _cmdline(pid: int) -> str:
    """Process ``pid``'s command line ("" once it has ended)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return ""


def _is_forkserver(parent: int, child: int) -> bool:
    """Whether ``child`` of process ``parent`` is its workers' forkserver: a fork of the parent
    (``rlpipe.processes.forkserver.fork_worker_server``; it shows the parent's command line,
    and the parent forks nothing else), or the one multiprocessing starts in place of a dead
    one."""
    cmdline = _cmdline(child)
    forked = cmdline != "" and cmdline == _cmdline(parent)
    return forked or "multiprocessing.forkserver" in cmdline


def forkserver_pid(pid: int) -> int | None:
    """The live forkserver of process ``pid`` (``rlpipe.processes.forkserver``), or None."""
    for child in child_pids(pid):
        if _is_forkserver(pid, child) and alive(child):
            return child
    return None


def worker_pids(pid: int) -> list[int]:
    """The multiprocessing workers of process ``pid``: its spawned children, or the children of
    its forkserver (``rlpipe.processes.forkserver.worker_context``)."""
    found = []
    for child in child_pids(pid):
        if _is_forkserver(pid, child):
            found.extend(child_pids(child))
        elif "spawn_main" in _cmdline(child):
            found.append(child)
    return found
