"""Checking recipe options before any work starts, and running a recipe from the command line.

A recipe's options are a dataclass whose field docstrings become ``--help`` (through tyro). Its
``main(cfg)`` first validates ``cfg`` with the checks below; each raises ``OptionError`` naming
the option (as spelled on the command line), the bad value and what would be accepted.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import signal
import sys
import traceback
import typing
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import tyro

T = TypeVar("T")


class OptionError(ValueError):
    """A recipe option holds a value the recipe cannot run with."""


class RunError(RuntimeError):
    """The run cannot go on (a worker died, say); the message says what happened."""


class NonFiniteError(RunError):
    """A loss or a parameter became NaN or infinite: the run stops, and the last checkpoint
    written before it is kept."""


def flag(name: str) -> str:
    """``step_reward`` -> ``--step-reward``, the spelling of the option on the command line."""
    return "--" + name.replace("_", "-")


def check_range(
    name: str,
    value: float,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Fail unless ``value`` lies in the interval (closed unless ``*_open``) from low to high."""
    ok = isinstance(value, int | float) and not math.isnan(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        left = "-inf" if low is None else f"{low:g}"
        right = "inf" if high is None else f"{high:g}"
        interval = f"{'(' if low_open or low is None else '['}{left}, {right}"
        interval += ")" if high_open or high is None else "]"
        raise OptionError(f"{flag(name)} must be in {interval}, got {value!r}")


def check_choice(name: str, value: Any, choices: tuple[Any, ...]) -> None:
    """Fail unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise OptionError(
            f"{flag(name)} must be one of {', '.join(map(str, choices))}, got {value!r}"
        )


def check_literals(cfg: Any, names: tuple[str, ...]) -> None:
    """``check_choice`` for each option in ``names``, against the values its ``Literal[...]``
    annotation (optionally ``| None``, then None is accepted too) in ``cfg``'s dataclass admits."""
    hints = typing.get_type_hints(type(cfg))
    for name in names:
        values = literal_values(hints[name])
        if values is None:
            raise TypeError(f"option {name!r} is not annotated with a Literal")
        if getattr(cfg, name) is not None or type(None) not in typing.get_args(hints[name]):
            check_choice(name, getattr(cfg, name), values)


class Checked:
    """A dataclass of options that validates itself: ``check()`` refuses a bad value before any
    work, naming the option. Every option annotated with a ``Literal`` is checked against its
    values (tyro enforces them only on the command line); each options class adds its own
    checks in a ``check`` that calls ``super().check()``."""

    def check(self) -> None:
        hints = typing.get_type_hints(type(self))
        literal = tuple(
            field.name
            for field in dataclasses.fields(self)  # type: ignore[arg-type]
            if literal_values(hints[field.name]) is not None
        )
        check_literals(self, literal)


def literal_values(hint: Any) -> tuple[Any, ...] | None:
    """The values of ``Literal[...]`` or ``Literal[...] | None``; None for any other hint."""
    if typing.get_origin(hint) is Literal:
        return typing.get_args(hint)
    members = [m for m in typing.get_args(hint) if m is not type(None)]
    if len(members) == 1 and typing.get_origin(members[0]) is Literal:
        return typing.get_args(members[0])
    return None


def cli(main: Callable[[T], Any], options: type[T], description: str | None = None) -> None:
    """Parse the command line into ``options``, run ``main`` and exit 2 on a bad option.

    A process started in the background by a non-interactive shell inherits SIGINT ignored;
    Ctrl-C's KeyboardInterrupt (a clean stop with a checkpoint) is restored for it."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    cfg = tyro.cli(options, description=description)
    status = 0
    try:
        main(cfg)
    except OptionError as error:
        print(f"error: {error}", file=sys.stderr)
        status = 2
    except RunError as error:
        print(f"error: {error}", file=sys.stderr)
        status = 1
    except Exception:
        traceback.print_exc()
        status = 1
    if status:
        # What the error's traceback kept alive (a TorchRL collector that failed half-way, say)
        # is finalised here, while threads can still start: TorchRL 0.14.1's weight-sync
        # schemes put a "stop" on a multiprocessing queue in __del__, which starts a thread,
        # and at interpreter exit that waits for ever.
        gc.collect()
        sys.exit(status)


def check_positive(cfg: Any, *names: str) -> None:
    """Fail unless each named int option of ``cfg`` is >= 1."""
    for name in names:
        value = getattr(cfg, name)
        if not isinstance(value, int) or value < 1:
            raise OptionError(f"{flag(name)} must be an int >= 1, got {value!r}")
