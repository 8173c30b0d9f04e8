"""Every process rlpipe starts, and their lifetimes: ``forkserver`` (the workers' forkserver,
preloaded with the learner's script, started before the options are parsed), ``worker_main``
(what that forkserver runs as the script), ``workers`` (the worker pool with its watchdog,
supervision and restarts with their count, and the ``PolicyWorker`` that pipelined
collection and background evaluation share) and ``hogwild`` (the learner's side of A3C's
hogwild workers). This package imports nothing itself: a recipe starts the forkserver from
it before torch is imported."""
