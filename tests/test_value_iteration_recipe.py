"""recipes/value_iteration.py: printed values, --json, and one clear error per bad option."""

import json
import subprocess
import sys

import pytest

from rlpipe.options import OptionError
from tests.conftest import load_recipe

vi = load_recipe("value_iteration")


def test_main_returns_the_chapter_grid(capsys):
    result = vi.main(vi.Options())
    V, Q = result["V"], result["Q"]
    # rows top first: row 0 is y = 3, row 2 is y = 1; column x - 1
    assert V[0][3] == pytest.approx(10.0) and V[0][2] == pytest.approx(8.0)
    assert V[2][1] == pytest.approx(3.122, abs=1e-3)
    assert Q["left"][2][1] == pytest.approx(0.629, abs=1e-3)
    assert V[1][1] is None and result["policy"][1][1] is None
    assert result["policy"][0][3] is None and result["policy"][0][2] == "right"
    assert result["bellman_residual"] < 1e-8
    printed = capsys.readouterr().out
    assert "3.122" in printed and "10.000" in printed and "→" in printed


def test_policy_iteration_agrees(capsys):
    a = vi.main(vi.Options(slip=0.2, gamma=0.95))
    b = vi.main(vi.Options(slip=0.2, gamma=0.95, method="policy-iteration"))
    for row_a, row_b in zip(a["V"], b["V"], strict=True):
        for x, y in zip(row_a, row_b, strict=True):
            assert x == y or x == pytest.approx(y, abs=1e-8)


def test_layout_file(tmp_path, capsys):
    path = tmp_path / "corridor.txt"
    path.write_text("S..G\n")
    V = vi.main(vi.Options(layout=path, gamma=0.5))["V"]
    # G: 10; next to it: -1 + 0.5 * 10 = 4; then -1 + 0.5 * 4 = 1; then -1 + 0.5 * 1 = -0.5
    assert V[0] == pytest.approx([-0.5, 1.0, 4.0, 10.0])


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"gamma": 1.5}, r"--gamma must be in \[0, 1\], got 1.5"),
        ({"slip": -0.1}, r"--slip must be in \[0, 1\], got -0.1"),
        ({"tol": 0.0}, r"--tol must be in \(0, inf\), got 0.0"),
        ({"step_reward": float("nan")}, r"--step-reward must be in"),
    ],
)
def test_bad_options_are_named(options, message):
    with pytest.raises(OptionError, match=message):
        vi.main(vi.Options(**options))


def test_bad_layout_file_is_named(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("..G\n.#x\n")
    with pytest.raises(OptionError, match=r"--layout .*row 2, column 3: unknown character 'x'"):
        vi.main(vi.Options(layout=path))
    with pytest.raises(OptionError, match="no such file"):
        vi.main(vi.Options(layout=tmp_path / "missing.txt"))


def test_command_line_json_and_error(root):
    script = str(root / "recipes" / "value_iteration.py")
    out = subprocess.run(
        [sys.executable, script, "--json", "--gamma", "0.9"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert set(data) >= {"V", "Q", "policy"}
    assert data["V"][2][1] == pytest.approx(3.122, abs=1e-3)
    bad = subprocess.run([sys.executable, script, "--gamma", "2"], capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "error: --gamma must be in [0, 1], got 2.0"


def test_path_gif_animates_the_greedy_path(tmp_path, capsys):
    from PIL import Image

    result = vi.main(vi.Options(path_gif=tmp_path / "path.gif"))
    assert result["path"] == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (4, 3)]
    gif = Image.open(tmp_path / "path.gif")
    assert gif.n_frames == 6 and gif.size == (320, 240)
    with pytest.raises(OptionError, match=r"--path-gif must end in \.gif"):
        vi.main(vi.Options(path_gif=tmp_path / "path.mp4"))
    with pytest.raises(OptionError, match=r"--path-start \(2, 2\): .*must not be a wall"):
        vi.main(vi.Options(path_gif=tmp_path / "p.gif", path_start=(2, 2)))
