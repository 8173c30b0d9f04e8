"""rlpipe.options.Checked: the intervals declared beside the fields are checked, by name."""

from dataclasses import dataclass
from typing import Annotated, Literal

import pytest

from rlpipe.options import FRACTION, UNIT, Checked, OptionError, Range


@dataclass
class Base(Checked):
    rate: Annotated[float, FRACTION] = 0.5
    discount: Annotated[float | None, UNIT] = None
    kind: Literal["a", "b"] = "a"


@dataclass
class Redeclared(Base):
    rate: float = 0.25
    width: Annotated[float, Range(0.0, 2.0, high_open=True)] = 1.0


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"rate": 0.0}, r"--rate must be in \(0, 1\], got 0.0"),
        ({"rate": float("nan")}, r"--rate must be in \(0, 1\], got nan"),
        ({"discount": 1.5}, r"--discount must be in \[0, 1\], got 1.5"),
        ({"width": 2.0}, r"--width must be in \[0, 2\), got 2.0"),
        ({"kind": "c"}, "--kind must be one of a, b, got 'c'"),
    ],
)
def test_a_value_outside_its_interval_is_named(options, message):
    with pytest.raises(OptionError, match=message):
        Redeclared(**options).check()


def test_a_field_redeclared_for_its_default_keeps_its_interval_and_none_passes():
    Redeclared().check()
    Redeclared(rate=1.0, discount=0.0, width=0.0).check()
    with pytest.raises(OptionError, match=r"--rate must be in \(0, 1\], got 1.5"):
        Redeclared(rate=1.5).check()
