"""Every notebook runs from a clean kernel; the maze notebook's numbers are checked."""

import os
import re

import nbformat
import pytest
from nbclient import NotebookClient


def _notebooks(root):
    return sorted((root / "notebooks").glob("*.ipynb"))


def _execute(path):
    nb = nbformat.read(path, as_version=4)
    env_backend = os.environ.pop("MPLBACKEND", None)  # let the kernel use its inline backend
    try:
        NotebookClient(
            nb,
            timeout=300,
            kernel_name="python3",
            resources={"metadata": {"path": str(path.parent)}},
        ).execute()
    finally:
        if env_backend is not None:
            os.environ["MPLBACKEND"] = env_backend
    return nb


def _stdout(nb):
    return "".join(
        o.get("text", "")
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("name") == "stdout"
    )


def test_there_are_notebooks(root):
    assert _notebooks(root)


@pytest.mark.parametrize("name", ["value_functions.ipynb"])
def test_notebook_runs_and_checks_the_chapter_numbers(root, name):
    nb = _execute(root / "notebooks" / name)
    images = sum(
        "image/png" in o.get("data", {})
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
    )
    assert images >= 3
    checked = re.search(
        r"checked: V\*\(2,1\) = ([\d.]+), Q\*\(\(2,1\), left\) = ([\d.]+)", _stdout(nb)
    )
    assert checked is not None
    assert float(checked.group(1)) == pytest.approx(3.122, abs=1e-3)
    assert float(checked.group(2)) == pytest.approx(0.629, abs=1e-3)


def test_every_notebook_is_listed(root):
    listed = {"value_functions.ipynb"}
    assert {p.name for p in _notebooks(root)} == listed
