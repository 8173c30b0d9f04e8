"""What the benchmarks that run a recipe once per seed share: the command line (their own
options, then ``--`` and the recipe's), the machine's description, and the folder the runs go
in (kept with ``--runs-dir``, else a temporary one)."""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import tempfile
from collections.abc import Iterator
from pathlib import Path


def split_recipe_options(argv: list[str]) -> tuple[list[str], list[str]]:
    """``argv`` split at its first ``--``: the benchmark's options, and the recipe's."""
    if "--" not in argv:
        return argv, []
    split = argv.index("--")
    return argv[:split], argv[split + 1 :]


def parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """An argument parser whose ``--help`` prints the module's docstring as written."""
    return argparse.ArgumentParser(
        prog=f"python benchmarks/{prog}.py",
        description=doc,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPUs"


@contextlib.contextmanager
def runs_folder(runs_dir: Path | None, prefix: str) -> Iterator[Path]:
    """``runs_dir`` (created), or a temporary folder removed afterwards."""
    if runs_dir is not None:
        runs_dir.mkdir(parents=True, exist_ok=True)
        yield runs_dir
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as scratch:
        yield Path(scratch)
