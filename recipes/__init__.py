"""One script per algorithm, each run as ``python recipes/<name>.py`` (``--help`` lists its
options); importable as ``recipes.<name>`` for tests, notebooks and sibling recipes."""
