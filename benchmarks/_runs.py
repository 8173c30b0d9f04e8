"""What the benchmarks share: the command line (their own options, then ``--`` and the
recipe's; a block-timing benchmark's ``--repeats`` and ``--min-time``, and ``per_call``), the
machine's description, the folder the runs go in (kept with ``--runs-dir``,
else a temporary one), and the code of a ``--baseline`` revision in a git worktree that is
removed afterwards."""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any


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


def per_call(fn: Callable[[], Any], min_time: float) -> float:
    """Seconds per call of ``fn``, over at least ``min_time`` seconds of calls."""
    fn()
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_time:
            return elapsed / calls


def timed_blocks(
    prog: str, doc: str | None, argv: list[str] | None, *, min_time: float, out_dir: Path
) -> argparse.Namespace:
    """The options of a benchmark that times blocks of calls taking turns (``--repeats``,
    ``--min-time``, ``--out-dir``), parsed from ``argv`` and checked."""
    cli = parser(prog, doc)
    cli.add_argument("--repeats", type=int, default=5, help="blocks of each (default 5)")
    cli.add_argument(
        "--min-time",
        type=float,
        default=min_time,
        help=f"seconds of calls in a block (default {min_time:g})",
    )
    cli.add_argument("--out-dir", type=Path, default=out_dir, help="where results go")
    args = cli.parse_args(argv)
    if args.repeats < 1 or args.min_time <= 0:
        cli.error(f"--repeats must be >= 1 and --min-time > 0, got {args.repeats}, {args.min_time}")
    return args


def machine() -> str:
    """The CPU model (from ``/proc/cpuinfo`` where there is one) and how many CPUs."""
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{model}, {os.cpu_count()} CPUs"


@contextlib.contextmanager
def runs_folder(runs_dir: Path | None, prefix: str) -> Iterator[Path]:
    """``runs_dir`` (created), or a temporary folder removed afterwards."""
    if runs_dir is not None:
        runs_dir.mkdir(parents=True, exist_ok=True)
        yield runs_dir
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as scratch:
        yield Path(scratch)


ROOT = Path(__file__).resolve().parents[1]


def is_revision(revision: str) -> bool:
    """Whether ``revision`` names a commit of this checkout's git repository."""
    check = ["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", f"{revision}^{{commit}}"]
    return subprocess.run(check, capture_output=True, check=False).returncode == 0


@contextlib.contextmanager
def baseline_tree(revision: str | None) -> Iterator[Path | None]:
    """A temporary git worktree of ``revision`` (None: no tree), removed afterwards."""
    if revision is None:
        yield None
        return
    with tempfile.TemporaryDirectory(prefix="rlpipe-baseline-") as parent:
        # git names the worktree's admin folder after the tree's basename: a unique one, so
        # that two benchmarks adding a tree at once do not race for the same name.
        tree = Path(parent) / Path(parent).name
        add = ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), revision]
        if subprocess.run(add, capture_output=True, text=True, check=False).returncode != 0:
            raise SystemExit(f"error: --baseline {revision!r} is not a revision of {ROOT}")
        try:
            yield tree
        finally:
            remove = ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)]
            subprocess.run(remove, capture_output=True, check=False)


def with_code(environment: Mapping[str, str], code: Path | None = None) -> dict[str, str]:
    """A copy of ``environment`` with ``code`` (a tree such as ``baseline_tree``'s; default:
    the tree this benchmark runs from) first on ``PYTHONPATH``, so that ``envs`` and ``rlpipe``
    are imported from it: an editable install would otherwise give every run the code of the
    checkout it was installed from, whatever worktree the benchmark runs in."""
    paths = [str(ROOT if code is None else code), *filter(None, [environment.get("PYTHONPATH")])]
    return {**environment, "PYTHONPATH": os.pathsep.join(paths)}
