"""Every process rlpipe starts, and their lifetimes: ``forkserver`` (the workers' forkserver, a
fork of the learner made after its imports), ``workers`` (the worker pool with its watchdog,
supervision and restarts with their count, and the ``PolicyWorker`` that pipelined
collection and background evaluation share) and ``hogwild`` (the learner's side of A3C's
hogwild workers). This package imports nothing itself: a recipe reads its command line before
torch is imported."""
