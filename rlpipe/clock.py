"""The time a user waits for: seconds since this process started, the clock of the start-up
figures a run reports (``startup_s``, ``first_frame_s``, ``keypress_to_goal_s`` in
``summary.json``). Standard library only, so that a recipe can read it before its imports."""

from __future__ import annotations

import os
import time

_IMPORTED = time.time()


def process_start() -> float:
    """When this process started, in seconds since the epoch: from ``/proc`` (the kernel's
    record of the process's creation, so the interpreter's own start-up counts), else the
    moment this module was imported."""
    try:
        with open("/proc/self/stat", "rb") as stat:
            # Field 22 (starttime, clock ticks after boot) follows the command name, which is
            # in parentheses and may hold spaces.
            after_name = stat.read().rsplit(b")", 1)[1].split()
        started_after_boot = int(after_name[19]) / os.sysconf("SC_CLK_TCK")
        with open("/proc/uptime", "rb") as uptime:
            now_after_boot = float(uptime.read().split()[0])
        return time.time() - (now_after_boot - started_after_boot)
    except (OSError, IndexError, ValueError):
        return _IMPORTED


_START: dict[int, float] = {}


def since_start() -> float:
    """Seconds since this process started (``process_start``; a forked child counts from its
    own start, not from its parent's)."""
    pid = os.getpid()
    if pid not in _START:
        _START[pid] = process_start()
    return time.time() - _START[pid]


_MARKS: dict[str, float] = {}


def mark(name: str) -> float:
    """Note ``since_start()`` under ``name`` the first time it is called with that name (a run's
    start-up steps: ``imports`` when a recipe's ``setup`` runs); return what was noted."""
    return _MARKS.setdefault(name, since_start())


def marks() -> dict[str, float]:
    """Every ``mark`` noted in this process, in seconds since it started."""
    return dict(_MARKS)
