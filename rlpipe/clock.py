"""The time a user waits for: seconds since this process started, the clock of the start-up
figures a run reports (``startup_s``, ``first_frame_s``, ``keypress_to_goal_s`` in
``summary.json``). Standard library only, so that a recipe can read it before its imports."""

from __future__ import annotations

import os
import time

_IMPORTED = time.time()
_IMPORTED_BY = os.getpid()

EXEC_SLACK_S = 5.0
"""A process whose kernel start lies more than this before this module's import was a shell
that ran other commands before it became Python (``bash -c "pip install ... && python
recipes/a3c.py"``): its clock starts at the import instead."""


def _kernel_start() -> float | None:
    """When the kernel created this process (its fork), in seconds since the epoch; None
    without ``/proc``."""
    try:
        with open("/proc/self/stat", "rb") as stat:
            # Field 22 (starttime, clock ticks after boot) follows the command name, which is
            # in parentheses and may hold spaces.
            after_name = stat.read().rsplit(b")", 1)[1].split()
        started_after_boot = int(after_name[19]) / os.sysconf("SC_CLK_TCK")
        with open("/proc/uptime", "rb") as uptime:
            now_after_boot = float(uptime.read().split()[0])
    except (OSError, IndexError, ValueError):
        return None
    return time.time() - (now_after_boot - started_after_boot)


def process_start() -> float:
    """When this process started, in seconds since the epoch: the kernel's record of its
    creation (so the interpreter's own start-up counts, and a worker forked from a server
    counts from its fork), else the moment this module was imported (no ``/proc``, or a shell
    that worked for a while before it ran Python, ``EXEC_SLACK_S``)."""
    started = _kernel_start()
    if started is None:
        return _IMPORTED
    if os.getpid() == _IMPORTED_BY and _IMPORTED - started > EXEC_SLACK_S:
        return _IMPORTED
    return started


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


class Startup:
    """A run's start-up, on this clock: made when the run's clock starts (``startup_s``: the
    imports, the envs and the model built), told of its first frames (``first_frame``);
    ``summary()`` holds both with the imports' mark."""

    def __init__(self) -> None:
        self.startup_s = since_start()
        self.first_frame_s: float | None = None

    def first_frame(self) -> None:
        if self.first_frame_s is None:
            self.first_frame_s = since_start()

    def summary(self) -> dict[str, float | None]:
        return {
            "startup_imports_s": marks().get("imports"),
            "startup_s": self.startup_s,
            "first_frame_s": self.first_frame_s,
        }
