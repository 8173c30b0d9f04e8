"""Imported by the workers' forkserver (``rlpipe.processes.forkserver.WORKER_PRELOAD``): runs the
learner's main script as a worker would import it (``__mp_main__``: its ``if __name__ ==
"__main__"`` blocks skipped), so that every module the script imports is loaded once, in the
server, before any worker is forked. Nothing happens where no script was named
(``rlpipe.processes.forkserver.start_worker_server`` names it), and a script that fails here is
left for each worker to import (and report) itself: the server must start either way."""

from __future__ import annotations

import contextlib
import os
import runpy

from rlpipe.processes.forkserver import MAIN_SCRIPT_VARIABLE

script = os.environ.pop(MAIN_SCRIPT_VARIABLE, None)
if script is not None:
    with contextlib.suppress(Exception):
        runpy.run_path(script, run_name="__mp_main__")
