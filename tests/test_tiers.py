"""The slow tier (``python -m pytest -m slow``; ``-m "not slow"`` is the quick one) names tests
that are there."""

from tests.conftest import ROOT


def test_every_test_the_slow_tier_names_is_there():
    from tests.conftest import SLOW_FILES, SLOW_TESTS

    sources = "".join(path.read_text() for path in (ROOT / "tests").glob("test_*.py"))
    assert all((ROOT / "tests" / name).is_file() for name in SLOW_FILES)
    assert [name for name in SLOW_TESTS if f"def {name}(" not in sources] == []
