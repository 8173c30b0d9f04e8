"""The README's code blocks run as written, and its results table is the one
``benchmarks/results_table.py`` writes."""

import re


def _python_block(readme: str, heading: str) -> str:
    section = re.split(r"\n##+ ", readme.split(f"## {heading}\n", 1)[1], maxsplit=1)[0]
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
    code = _python_block((root / "docs" / "recipes.md").read_text(), "Exact tabular solvers")
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["V_pi"].shape == namespace["solution"].V.shape


def test_the_results_table_is_the_one_the_script_writes(root):
    import sys

    sys.path.insert(0, str(root))
    from benchmarks import results_table

    readme = (root / "README.md").read_text()
    assert results_table.with_table(readme, results_table.table()) == readme, (
        "README.md's results block differs: run python benchmarks/results_table.py"
    )
