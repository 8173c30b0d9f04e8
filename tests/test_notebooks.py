"""Every notebook runs from a clean kernel; the maze notebook's numbers are checked."""

import os
import re

import nbformat
import pytest
from nbclient import NotebookClient


def _notebooks(root):
    return sorted((root / "notebooks").glob("*.ipynb"))


def _execute(path, tmp_path):
    """Run the notebook in a fresh kernel whose temporary files (the learning notebook's run
    directories) go under ``tmp_path``."""
    nb = nbformat.read(path, as_version=4)
    env_backend = os.environ.pop("MPLBACKEND", None)  # let the kernel use its inline backend
    gl_backend = os.environ.get("MUJOCO_GL")
    os.environ["MUJOCO_GL"] = "egl"  # the learning notebook draws the cart-pole off-screen
    tmpdir = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = str(tmp_path)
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
        if gl_backend is None:
            os.environ.pop("MUJOCO_GL")
        else:
            os.environ["MUJOCO_GL"] = gl_backend
        if tmpdir is None:
            os.environ.pop("TMPDIR")
        else:
            os.environ["TMPDIR"] = tmpdir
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
def test_notebook_runs_and_checks_the_chapter_numbers(root, name, tmp_path):
    nb = _execute(root / "notebooks" / name, tmp_path)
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


def test_learning_notebook_runs_and_checks_its_estimates(root, tmp_path):
    nb = _execute(root / "notebooks" / "learning_value_functions.ipynb", tmp_path)
    out = _stdout(nb)
    errors = re.search(r"max \|V - V\^pi\|: MC ([\d.]+), TD\(0\) ([\d.]+)", out)
    assert errors is not None
    assert float(errors.group(1)) < 0.2 and float(errors.group(2)) < 0.2
    q = re.search(r"Q-learning slip 0.0: max \|Q - Q\*\| = ([\d.]+), greedy optimal: True", out)
    assert q is not None and float(q.group(1)) < 0.1
    assert re.search(r"SARSA      slip 0.0: .*greedy optimal: True", out)
    critic = re.search(r"V\(upright, at rest\) = ([-\d.]+), V\(hanging.*\) = ([-\d.]+)", out)
    assert critic is not None and float(critic.group(1)) > float(critic.group(2))
    drawn = re.search(r"checked: 6 frames drawn, episode return ([\d.]+)", out)
    assert drawn is not None and 0.0 <= float(drawn.group(1)) <= 1000.0
    strip = nb.cells[-1].outputs
    assert any("image/png" in o.get("data", {}) for o in strip), "no strip of cart-pole frames"


def test_every_notebook_is_listed(root):
    listed = {"value_functions.ipynb", "learning_value_functions.ipynb"}
    assert {p.name for p in _notebooks(root)} == listed
