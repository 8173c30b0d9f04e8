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


@dataclasses.dataclass(frozen=True)
class Range:
    """The interval (closed unless ``*_open``) an option's value must lie in, declared with its
    field and checked by ``Checked.check``: ``gamma: Annotated[float, UNIT] = 0.99``. An
    optional option's None is accepted."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def check(self, name: str, value: Any) -> None:
        ok = isinstance(value, int | float) and not math.isnan(value)
        if ok and self.low is not None:
            ok = value > self.low if self.low_open else value >= self.low
        if ok and self.high is not None:
            ok = value < self.high if self.high_open else value <= self.high
        if not ok:
            left = "-inf" if self.low is None else f"{self.low:g}"
            right = "inf" if self.high is None else f"{self.high:g}"
            interval = f"{'(' if self.low_open or self.low is None else '['}{left}, {right}"
            interval += ")" if self.high_open or self.high is None else "]"
            raise OptionError(f"{flag(name)} must be in {interval}, got {value!r}")


UNIT = Range(0.0, 1.0)
"""[0, 1]: a discount, a probability."""
FRACTION = Range(0.0, 1.0, low_open=True)
"""(0, 1]: a step size, a share of the run."""
POSITIVE = Range(0.0, low_open=True)
NON_NEGATIVE = Range(0.0)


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
    values (tyro enforces them only on the command line), and every option annotated
    ``Annotated[..., Range(...)]`` against its interval; each options class adds its other
    checks in a ``check`` that calls ``super().check()``."""

    def check(self) -> None:
        for name, bounds in _ranges(type(self)).items():
            value = getattr(self, name)
            if value is not None:
                for bound in bounds:
                    bound.check(name, value)
        hints = typing.get_type_hints(type(self))
        literal = tuple(
            field.name
            for field in dataclasses.fields(self)  # type: ignore[arg-type]
            if literal_values(hints[field.name]) is not None
        )
        check_literals(self, literal)


def _ranges(options: type) -> dict[str, set[Range]]:
    """Each field's ``Range``s, from its annotation in every class that declares it (a recipe
    that redeclares a field to change its default keeps the interval of the class it came
    from)."""
    ranges: dict[str, set[Range]] = {}
    for klass in options.__mro__:
        if dataclasses.is_dataclass(klass):
            for name, hint in typing.get_type_hints(klass, include_extras=True).items():
                found = {m for m in getattr(hint, "__metadata__", ()) if isinstance(m, Range)}
                ranges.setdefault(name, set()).update(found)
    return ranges


def literal_values(hint: Any) -> tuple[Any, ...] | None:
    """The values of ``Literal[...]`` or ``Literal[...] | None``; None for any other hint."""
    if typing.get_origin(hint) is Literal:
        return typing.get_args(hint)
    members = [m for m in typing.get_args(hint) if m is not type(None)]
    if len(members) == 1 and typing.get_origin(members[0]) is Literal:
        return typing.get_args(members[0])
    return None


def parse(options: type[T], description: str | None = None, args: list[str] | None = None) -> T:
    """The ``options`` dataclass from the command line (``args``, default ``sys.argv``): tyro's
    ``--help`` and its errors for an unknown flag or a value of the wrong type exit here.

    A process started in the background by a non-interactive shell inherits SIGINT ignored;
    Ctrl-C's KeyboardInterrupt (a clean stop with a checkpoint) is restored for it."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    return tyro.cli(options, description=description, args=args)


def run(main: Callable[[T], Any], cfg: T) -> None:
    """Run ``main(cfg)``; exit 2 on a bad option (one line naming it), 1 on a failed run.

    Where ``main`` is the program's own (the script run as ``__main__``), what the imports
    made is first frozen out of the garbage collector's reach (``gc.freeze``): the
    interpreter's exit would otherwise collect over the whole import graph of torch,
    tensordict and TorchRL, which keeps the prompt from returning for seconds after the
    summary. What the run itself makes is collected as usual. A test or notebook that calls
    ``run`` keeps its collector as it was."""
    if getattr(main, "__module__", None) == "__main__":
        gc.freeze()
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


def check_layers(hidden: tuple[int, ...]) -> None:
    """Fail unless ``--hidden`` names at least one layer, each of size >= 1."""
    if not hidden or min(hidden) < 1:
        raise OptionError(f"--hidden must be positive layer sizes, got {hidden}")


def check_positive(cfg: Any, *names: str) -> None:
    """Fail unless each named int option of ``cfg`` is >= 1."""
    for name in names:
        value = getattr(cfg, name)
        if not isinstance(value, int) or value < 1:
            raise OptionError(f"{flag(name)} must be an int >= 1, got {value!r}")
