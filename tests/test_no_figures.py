"""Code and ``--help`` say what and why; measured figures live in benchmarks/results/ and
docs/experiments.md. This scans every docstring and comment of ``rlpipe/``, ``envs/`` and
``recipes/``, and each recipe's ``--help``, for what a measurement looks like:

- an estimate: a number after "about", "~" or "roughly";
- a ratio (``1.5x``, ``20-30x``) or a percentage;
- a time in microseconds;
- a count of runs or seeds (``9 of 10``, ``10 / 10``, ``3 seeds``, ``seed 4``);
- a year, outside a citation (``Mnih et al. 2016`` is one), or a month and a year;
- a cost in milliseconds (``4 ms for the batch``) or in a fraction of another
  (``half its time``, ``a third of the cost``);
- a machine's size (``a 2-core machine``);
- a machine's letter or an ordinal of the work (``machine C``, ``round 3``, ``stop 40``).

A default's value, a physical constant (dm-control's 10 ms control step) or a parameter
(``every 0.5 s``) is none of these, so the rule needs no list of exceptions.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest
import tyro

from rlpipe.harness import help_text
from tests.conftest import load_recipe

ROOT = Path(__file__).resolve().parents[1]

MONTHS = "January|February|March|April|May|June|July|August|September|October|November|December"
MEASUREMENT = re.compile(
    "|".join(
        [
            r"(?:\babout|~|\broughly) ?\d",
            r"\b\d+(?:\.\d+)?(?:-\d+(?:\.\d+)?)?x\b",
            r"\d ?%",
            r"\d ?(?:us|µs)\b",
            r"\b\d+ (?:of|/) \d+\b",
            r"\b\d+ seeds\b|\bseeds? \d",
            r"\b(?:19|20)\d\d\b",
            rf"\b(?:{MONTHS}) (?:19|20)\d\d\b",
            r"\d ?ms for\b",
            r"\b(?:half|a third|a quarter|twice) (?:its|the|of the) (?:time|cost)\b",
            r"\b\d+-(?:core|CPU)\b",
            r"\bmachine [A-Z]\b|\bround \d|\bstop \d",
        ]
    )
)
CITATION = re.compile(
    rf"(?!(?:{MONTHS})\b)[A-Z][\w-]+(?:\s+et al\.|\s+&\s+[A-Z][\w-]+)?,?\s+(?:19|20)\d\d"
)


def measurements(text: str) -> list[str]:
    text = CITATION.sub("", text)
    return [
        text[max(0, m.start() - 40) : m.end() + 20].replace("\n", " ")
        for m in MEASUREMENT.finditer(text)
    ]


def prose(path: Path) -> list[tuple[int, str]]:
    """The docstrings (and attribute docstrings) and comments of a source file."""
    source = path.read_text()
    found = [
        (node.lineno, node.value.value)
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    ]
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            found.append((token.start[0], token.string))
    return found


def test_the_rule_catches_measurements_and_spares_constants_and_citations():
    for text in (
        "about 8 s of CPU",
        "0.6-0.7x its time",
        "13% of the step",
        "56 us a call",
        "9 of 10 seeds",
        "seed 4 stalled",
        "in December 2026",
        "on machine C",
        "runs from December 2026 on",
        "(4 ms for the 64 frames of a batch)",
        "in half its time on a small batch",
        "at a third of the cost",
        "on a loaded 2-core machine",
    ):
        assert measurements(text), text
    for text in (
        "(Mnih et al. 2016)",
        "dm-control's 10 ms control step",
        "every 0.5 s",
        "Rummery & Niranjan 1994",
        "default 400,000 frames",
        "gain 0.01",
        "each of dm-control's 10 ms control steps",
        "10 ms a control step",
        "every core of the machine",
    ):
        assert not measurements(text), text


def test_no_measured_figure_in_a_docstring_or_comment():
    found = [
        f"{path.relative_to(ROOT)}:{line}: {hit}"
        for folder in ("rlpipe", "envs", "recipes")
        for path in sorted((ROOT / folder).rglob("*.py"))
        for line, text in prose(path)
        for hit in measurements(text)
    ]
    assert not found, "measurements belong in docs/experiments.md:\n" + "\n".join(found)


RECIPES = sorted(p.stem for p in (ROOT / "recipes").glob("*.py") if p.stem != "__init__")


@pytest.mark.parametrize("recipe", RECIPES)
def test_no_measured_figure_in_a_recipes_help(recipe, capsys):
    module = load_recipe(recipe)
    description = help_text(getattr(module, "ENV_DEFAULTS", None), module.__doc__)
    with pytest.raises(SystemExit):
        tyro.cli(module.Options, args=["--help"], description=description)
    shown = capsys.readouterr().out
    assert "--" in shown, shown
    assert not measurements(shown), measurements(shown)
