"""The README's code blocks run as written."""

import re


def _python_block(readme: str, heading: str) -> str:
    section = readme.split(f"## {heading}", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, f"no python block under '## {heading}'"
    return blocks[-1]


def test_new_loss_example_runs(root):
    code = _python_block((root / "README.md").read_text(), "Losses that compose")
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    out = namespace["out"]
    assert {"loss_policy", "loss_value", "loss_entropy", "clip_fraction"} <= set(out.keys())
    assert namespace["batch"]["state_value"].shape == (4, 64, 1)


def test_tabular_example_runs(root):
    code = _python_block((root / "README.md").read_text(), "Exact tabular solvers")
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["V_pi"].shape == namespace["solution"].V.shape
