"""How worker processes start: from a forkserver that has imported torch and torchrl once.

This module imports nothing but the standard library, so that a recipe can start the server
before it imports torch itself: the server's imports then run on another core while the
recipe's own run (``start_worker_server``).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver
import sys

WORKER_PRELOAD = ("torch", "tensordict", "torchrl", "envs", "rlpipe.losses", "rlpipe.models")
"""What the forkserver imports once, so that a worker it forks starts with them loaded."""


def worker_context() -> multiprocessing.context.BaseContext:
    """The start method of worker processes (A3C's workers, TorchRL's multiprocess collectors).

    On Linux: a forkserver that has imported ``WORKER_PRELOAD``. A spawned worker imports torch,
    torchrl and dm-control itself, about 8 s of CPU on a 2-core machine, so a replaced worker or
    a short run waits for it; a forked one starts at once, and from a process that has run no
    torch code, so none of the parent's threads or CUDA state is copied. It becomes the global
    start method, which TorchRL's collectors read: importing torchrl sets spawn there, and that
    is replaced (fork, chosen on purpose, is kept). Elsewhere: spawn.
    """
    if sys.platform != "linux":
        return multiprocessing.get_context("spawn")
    chosen = multiprocessing.get_start_method(allow_none=True)
    if chosen in (None, "spawn"):
        multiprocessing.set_forkserver_preload(list(WORKER_PRELOAD))
        multiprocessing.set_start_method("forkserver", force=True)
        chosen = "forkserver"
    return multiprocessing.get_context(chosen)


def start_worker_server() -> None:
    """Start ``worker_context``'s forkserver now rather than at the first worker. Called before
    a recipe imports torch, the server's imports (about 6 s of CPU on a 2-core machine) overlap
    the recipe's, instead of delaying its first worker after the run's clock has started."""
    if worker_context().get_start_method() == "forkserver":
        multiprocessing.forkserver.ensure_running()
