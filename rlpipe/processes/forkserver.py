"""How worker processes start, and how they end with the learner that started them.

Workers start from a forkserver that is a fork of the learner, made once the learner has
imported torch, torchrl and the recipe, and before it has run any of them
(``fork_worker_server``): the imports are paid once, by the learner, and each worker starts with
them loaded. This module imports nothing but the standard library, so that a recipe's command
line can be read before torch is imported.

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
import gc
import importlib
import multiprocessing
import multiprocessing.connection
import multiprocessing.context
import multiprocessing.forkserver
import multiprocessing.resource_tracker
import multiprocessing.util
import os
import select
import signal
import socket
import sys
import threading
import time
import traceback
from typing import Any, NoReturn

WORKER_PRELOAD = (
    "torch",
    "tensordict",
    "torchrl",
    "envs._make",
    "rlpipe.losses",
    "rlpipe.models",
)
"""What a worker needs loaded when it is forked: ``fork_worker_server`` imports it before it
forks the server, and the forkserver multiprocessing starts in place of a dead one imports it."""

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


def fork_worker_server() -> None:
    """Start ``worker_context``'s forkserver now, as a fork of this process: call it where the
    recipe's imports are done and before it runs torch code, uses CUDA or starts a thread, so
    that every worker the server forks starts with this process's modules loaded (and
    ``WORKER_PRELOAD``, imported here first) and with none of its run's state. The forkserver
    that multiprocessing starts on its own (at the first worker, or in place of one that died)
    is a new interpreter that imports ``WORKER_PRELOAD`` again: seconds of CPU, which on a
    machine with one core free delay the first frame by as much again. Where the start method
    is not the forkserver (spawn, off Linux): nothing to do."""
    context = worker_context()
    if context.get_start_method() != "forkserver":
        return
    for module in WORKER_PRELOAD:
        importlib.import_module(module)
    if threading.active_count() > 1:
        raise RuntimeError(
            "fork_worker_server must run before this process starts a thread (it has "
            f"{threading.active_count()}): a thread's locks would be copied held"
        )
    if sys.modules["torch"].cuda.is_initialized():
        raise RuntimeError(
            "fork_worker_server must run before this process uses CUDA: a forked process "
            "cannot use the CUDA context it copies"
        )
    server: Any = multiprocessing.forkserver._forkserver
    with server._lock:
        multiprocessing.resource_tracker.ensure_running()
        if server._forkserver_pid is not None:
            return
        # multiprocessing.forkserver.ForkServer.ensure_running's protocol, forked rather than
        # executed: a listening socket that clients connect to, and an "alive" pipe whose end of
        # file (every client gone) ends the server.
        with socket.socket(socket.AF_UNIX) as listener:
            address = multiprocessing.connection.arbitrary_address("AF_UNIX")  # type: ignore[attr-defined]
            listener.bind(address)
            if not multiprocessing.util.is_abstract_socket_namespace(address):
                os.chmod(address, 0o600)
            listener.listen()
            alive_r, alive_w = os.pipe()
            sys.stdout.flush()
            sys.stderr.flush()  # or a worker's exit would write this process's buffers again
            # The imports' objects out of the collector's reach, in this process and in every
            # worker: a collection would write to each one's header, copying the pages the
            # fork shares.
            gc.freeze()
            pid = os.fork()
            if pid == 0:
                _serve(listener.fileno(), alive_r, alive_w)
            os.close(alive_r)
        server._forkserver_address = address
        server._forkserver_alive_fd = alive_w
        server._forkserver_pid = pid


def _serve(listener_fd: int, alive_r: int, alive_w: int) -> NoReturn:
    """The forked server's life: multiprocessing's forkserver loop, until every client has gone;
    then out, without this process's exit handlers (they are the learner's)."""
    code = 0
    try:
        os.close(alive_w)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        server: Any = multiprocessing.forkserver._forkserver
        server._lock = threading.Lock()  # held by the parent at the fork
        multiprocessing.forkserver.main(listener_fd, alive_r, [])
    except SystemExit:
        pass
    except BaseException:
        code = 1
        traceback.print_exc()
        sys.stderr.flush()
    finally:
        os._exit(code)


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
