"""The README's results table, written from the seed counts in ``benchmarks/results``: one row
per ``seeds-<recipe>-<env>[-load].json`` (what ``benchmarks/seeds.py`` writes), each linking
the page with its seeds, command, CPU model and date.

    python benchmarks/results_table.py           # rewrite the README's results block
    python benchmarks/results_table.py --check   # exit 1 if the block is not the table

The block lies between ``<!-- results:start -->`` and ``<!-- results:end -->``;
``tests/test_readme.py`` checks that it equals this script's output.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
sys.path.insert(0, str(ROOT))

from benchmarks._runs import parser as make_parser  # noqa: E402
from benchmarks.seeds import CRITERIA  # noqa: E402

START, END = "<!-- results:start -->", "<!-- results:end -->"
RECIPES = ("a3c", "ga3c", "a2c", "ppo", "reinforce", "dqn", "q_learning", "sarsa", "td_evaluation")
ENVS = (
    "cartpole-balance",
    "cartpole-balance_sparse",
    "cartpole-swingup",
    "cartpole-swingup_sparse",
    "CartPole-v1",
    "maze",
)


def _order(result: dict[str, Any]) -> tuple[int, int, bool]:
    return RECIPES.index(result["recipe"]), ENVS.index(result["env"]), bool(result["load"])


def _interval(low: float | None, high: float | None) -> str:
    return "-" if low is None or high is None else f"[{low:.1f}, {high:.1f}]"


def row(result: dict[str, Any], page: str) -> str:
    """One table row of a seed count (its time flagged when the page carries a note on how it
    ran)."""
    s, seeds = result["summary"], result["summary"]["seeds"]
    recipe = result["recipe"] + (", one core busy" if result["load"] else "")
    iqm = s.get("final_iqm")
    final = "-" if iqm is None else f"{iqm:.1f} {_interval(*s['final_iqm_ci95'])}"
    if s.get("goal") is None:
        reached = f"{s['meets_criteria']} / {seeds}"
        held, time, goal = "-", "-", CRITERIA[result["recipe"]][0]
    else:
        reached, held = f"{s['reached']} / {seeds}", f"{s['final_holds']} / {seeds}"
        median = s["time_to_goal_median_s"]
        time = "-" if median is None else f"{median:.1f} "
        time += _interval(s["time_to_goal_q25_s"], s["time_to_goal_q75_s"])
        goal = f"{s['goal']:g}"
        if "note" in result:
            time += " (see its note)"
    keypress = s.get("keypress_to_goal_s_median")
    waited = "-" if keypress is None else f"{keypress:.1f}"
    cells = [recipe, result["env"], reached, held, time, waited, final, goal, f"[seeds]({page})"]
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def table(results: Path = RESULTS) -> str:
    """The results block's text: the table of every seed count in ``results``."""
    counts = []
    for path in sorted(results.glob("seeds-*.json")):
        result = json.loads(path.read_text())
        page = path.with_suffix(".md").relative_to(ROOT).as_posix()
        counts.append((result, page))
    counts.sort(key=lambda count: _order(count[0]))
    lines = [
        "| recipe | env | reached / run | final policy holds it | time to goal, median [IQR] s "
        "| keypress to goal, median s | final return IQM [95% CI] | goal | per seed |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *(row(result, page) for result, page in counts),
    ]
    return "\n".join(lines) + "\n"


def with_table(readme: str, block: str) -> str:
    """``readme`` with the text between its markers replaced by ``block``."""
    if START not in readme or END not in readme:
        raise SystemExit(f"error: README.md has no {START} ... {END} block")
    head, rest = readme.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{block}{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    parser = make_parser("results_table", __doc__)
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if README.md's block is not the table"
    )
    args = parser.parse_args(argv)
    readme = README.read_text()
    updated = with_table(readme, table())
    if args.check:
        if updated != readme:
            print("README.md's results block is not the table: run benchmarks/results_table.py")
            return 1
        return 0
    README.write_text(updated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
