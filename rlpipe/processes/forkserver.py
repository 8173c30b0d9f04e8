"""How worker processes start, and how they end with the learner that started them.

Workers start from a forkserver that has imported torch and torchrl once. This module imports
nothing but the standard library, so that a recipe can start the server before it imports torch
itself: the server's imports then run on another core while the recipe's own run
(``start_worker_server``).

A forkserver's children are not the learner's children, so neither a parent-death signal nor
``os.getppid()`` tells them that the learner has gone; and each child holds the forkserver's
"alive" pipe and the resource tracker's, so a worker that outlives its learner keeps both of
them running too. ``exit_with`` gives a worker a thread that waits on the learner's pidfd and
ends the worker the moment the learner ends, SIGKILL included; ``stop_helpers`` ends the
forkserver and the resource tracker when the learner's interpreter exits, so a run that returns
leaves no process of its own behind.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver
import multiprocessing.resource_tracker
import multiprocessing.util
import os
import select
import signal
import sys
import threading
import time

WORKER_PRELOAD = (
    "torch",
    "tensordict",
    "torchrl",
    "envs._make",
    "rlpipe.losses",
    "rlpipe.models",
    "rlpipe.processes.worker_main",
)
"""What the forkserver imports once, so that a worker it forks starts with them loaded; the
last is the script ``start_worker_server`` was called from, with all that it imports."""

MAIN_SCRIPT_VARIABLE = "RLPIPE_WORKER_MAIN"
"""The environment variable through which ``start_worker_server`` names the script that
``rlpipe.processes.worker_main`` runs in the forkserver."""

LEARNER_GONE_EXIT_CODE = 75
"""A worker's exit status when it ended because its learner had ended."""

_stop_registered = False


def worker_context() -> multiprocessing.context.BaseContext:
    """The start method of worker processes (A3C's workers, TorchRL's multiprocess collectors).

    On Linux: a forkserver that has imported ``WORKER_PRELOAD``. A spawned worker imports torch,
    torchrl and dm-control itself, seconds of CPU, so a replaced worker or
    a short run waits for it; a forked one starts at once, and from a process that has run no
    torch code, so none of the parent's threads or CUDA state is copied. It becomes the global
    start method, which TorchRL's collectors read: importing torchrl sets spawn there, and that
    is replaced (fork, chosen on purpose, is kept). Elsewhere: spawn. The forkserver and the
    resource tracker are stopped when this interpreter exits (``stop_helpers``).
    """
    global _stop_registered
    if sys.platform != "linux":
        return multiprocessing.get_context("spawn")
    chosen = multiprocessing.get_start_method(allow_none=True)
    if chosen in (None, "spawn"):
        multiprocessing.set_forkserver_preload(list(WORKER_PRELOAD))
        multiprocessing.set_start_method("forkserver", force=True)
        chosen = "forkserver"
    if not _stop_registered:
        # Exit priority below 0: it runs after multiprocessing's own finalizers (priority 0:
        # unlinking semaphores, which talks to the resource tracker) and after the daemonic
        # children are joined, as the last thing multiprocessing does at exit.
        multiprocessing.util.Finalize(None, stop_helpers, exitpriority=-100)
        _stop_registered = True
    return multiprocessing.get_context(chosen)


def start_worker_server(argv: list[str] | None = None) -> None:
    """Start ``worker_context``'s forkserver now rather than at the first worker, preloading
    the script it is called from (``rlpipe.processes.worker_main``). Called before a recipe imports
    torch, the server's imports (seconds of CPU) overlap the recipe's, instead of delaying its
    first worker after the run's clock has started. Not started where the command line
    ``argv`` asks for ``--help``: nothing will run."""
    if argv is not None and {"-h", "--help"} & set(argv):
        return
    if worker_context().get_start_method() != "forkserver":
        return
    # A worker looks its function up in the learner's main script, which it imports as
    # ``__mp_main__`` (and, with it, all that the script imports) unless the forkserver has.
    # Python 3.11's forkserver is meant to preload it (its "__main__" entry) but is never told
    # where it is, so the script's path goes by the environment, to rlpipe.processes.worker_main.
    script = getattr(sys.modules["__main__"], "__file__", None)
    if script is not None:
        os.environ[MAIN_SCRIPT_VARIABLE] = os.path.abspath(script)
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        os.environ.pop(MAIN_SCRIPT_VARIABLE, None)


def _reap(pid: int, timeout: float) -> bool:
    """Wait up to ``timeout`` seconds for child ``pid`` to exit; whether it did."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return True
        if done:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)


def stop_helpers(timeout: float = 5.0) -> None:
    """End this process's forkserver and resource tracker, and wait for each (up to
    ``timeout`` seconds) so that neither outlives the process.

    Each helper exits at the end-of-file of a pipe that this process, and every worker forked
    for it, holds the write end of; closing ours is multiprocessing's own way to stop them (its
    private ``_stop``, which would wait without a bound for a worker still running). The
    forkserver is also sent SIGTERM: it has nothing to clean up, and the interpreter's exit
    with torch loaded would take it over a second. Call it once the workers have ended."""
    server = multiprocessing.forkserver._forkserver
    tracker = multiprocessing.resource_tracker._resource_tracker
    helpers = ((server, "_forkserver_alive_fd", "_forkserver_pid"), (tracker, "_fd", "_pid"))
    for helper, fd_name, pid_name in helpers:
        fd, pid = getattr(helper, fd_name, None), getattr(helper, pid_name, None)
        if fd is None:
            continue
        with contextlib.suppress(OSError):
            os.close(fd)
        setattr(helper, fd_name, None)
        if pid is None:
            continue
        if helper is server:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGTERM)
        if _reap(pid, timeout):
            setattr(helper, pid_name, None)


def exit_with(pid: int) -> None:
    """End this process with status ``LEARNER_GONE_EXIT_CODE`` as soon as process ``pid`` has
    ended, however it ended: a daemon thread waits on ``pid``'s pidfd (Linux 5.3+), or, where
    there is none, checks every 0.5 s whether ``pid`` is still this process's parent (a spawned
    worker's case). Call it first thing in a worker, with the learner's pid."""
    try:
        pidfd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        pidfd = None
    if pidfd is None and os.getppid() != pid:
        raise RuntimeError(
            f"cannot watch process {pid}: no pidfd here and it is not this process's parent"
        )

    def watch() -> None:
        if pidfd is not None:
            select.select([pidfd], [], [])
        else:
            while os.getppid() == pid:
                time.sleep(0.5)
        os._exit(LEARNER_GONE_EXIT_CODE)

    threading.Thread(target=watch, name=f"exit-with-{pid}", daemon=True).start()
