"""Seed benchmark: a recipe's default command once per seed, and what the seeds say together.

    python benchmarks/seeds.py --recipe a3c --env cartpole-balance --seeds 20
    python benchmarks/seeds.py --recipe a3c --env cartpole-balance --seeds 20 --load
    python benchmarks/seeds.py --recipe ppo --env CartPole-v1 --seeds 10 --within 7
    python benchmarks/seeds.py --recipe a3c --seeds 10 --tag entropy -- --entropy-coef 0.01
    python benchmarks/seeds.py --recipe q_learning --env maze --seeds 3

Each seed runs ``python recipes/<recipe>.py --env E --seed S`` (plus the options after ``--``) in
a fresh process, one after the other. From each run's ``metrics.csv`` and ``summary.json`` it
takes the wall time and frames at which an evaluation first reached the goal, the best periodic
evaluation and the final policy's return (``final_eval_return``: the recipes evaluate it on
``--final-eval-episodes`` episodes). Over the seeds it reports the fraction that reached the goal,
the fraction whose final policy holds it, the median and interquartile range of the time to the
goal, and the interquartile mean (IQM) of the final return with its 95% stratified bootstrap
interval, computed by ``rliable`` (Agarwal et al. 2021). Each seed's table row also gives the
peak resident memory of the run's largest process, and what the recipe's summary reports
beyond returns: DQN's replay bytes per transition; on the maze, where a recipe is judged by the
exact solution rather than by a return (``CRITERIA``: Q-learning's max |Q - Q*| and greedy
optimality, SARSA's greedy optimality, TD evaluation's max |V - V^pi|), those errors, and the
count of seeds that meet the criteria.

What the user waits for is timed from the spawn of each run's process, the same way for any
revision: start-up to the run's clock (its ``config.json`` is written as the clock starts),
the first logged frame (the first ``metrics.csv`` row past frame 0), and the keypress to the
first evaluation at the goal (start-up plus the run's time to the goal); beside them the run's
own split (``summary.json``: imports, evaluations' share of the training wall time, a worker's
seconds collecting and updating, where the recipe reports them).

``--load`` keeps one busy process spinning on one core for the whole benchmark: users' machines
are not idle, and asynchronous runs change with the schedule.

``--baseline REV`` also runs each seed with the code of git revision ``REV`` (a worktree,
removed afterwards), right before or after the current code's (alternating), and reports both
and their ratios: a speed-up measured in one run, on the same seeds. Where a recipe is
deterministic (ppo, a2c, reinforce, dqn on a fixed seed) and the change keeps its numbers, the
frames to the goal are the same and the times compare the code alone.

    python benchmarks/seeds.py --recipe ppo --seeds 3 --baseline HEAD~1 -- --total-frames 100000

Writes ``benchmarks/results/seeds-<recipe>-<env>[-load][-<tag>][-vs-<REV>].md`` and ``.json``,
anew after every seed, so a benchmark stopped part-way keeps the seeds it finished.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

from benchmarks._runs import (  # noqa: E402
    baseline_tree,
    is_revision,
    machine,
    runs_folder,
    split_recipe_options,
    with_code,
)
from benchmarks._runs import parser as make_parser  # noqa: E402
from rlpipe.config import GOALS  # noqa: E402
from rlpipe.plot import read_metrics  # noqa: E402
from rlpipe.trainer import raise_interrupt  # noqa: E402

BOOTSTRAP_REPS = 10_000
RECIPES = ("a3c", "ga3c", "a2c", "ppo", "reinforce", "dqn", "q_learning", "sarsa", "td_evaluation")

CRITERIA: dict[str, tuple[str, Callable[[dict[str, Any]], bool]]] = {
    "q_learning": (
        "max |Q - Q*| <= 0.05 and the greedy policy optimal",
        lambda s: s["max_abs_q_error"] <= 0.05 and s["greedy_optimal"] == 1.0,
    ),
    "sarsa": ("the greedy policy optimal", lambda s: s["greedy_optimal"] == 1.0),
    "td_evaluation": (
        "max |V - V^pi| <= 0.05 for Monte Carlo and TD(0)",
        lambda s: max(s["mc_max_abs_error"], s["td0_max_abs_error"]) <= 0.05,
    ),
}
"""What the tabular recipes are judged by: their summary against the maze's exact solution."""

REPORTED = {
    "buffer_bytes_per_transition": ("replay bytes / transition", ".0f"),
    "max_abs_q_error": ("max abs(Q - Q*)", ".2g"),
    "greedy_optimal": ("greedy optimal", ".0f"),
    "mc_max_abs_error": ("MC max abs(V - V^pi)", ".3f"),
    "td0_max_abs_error": ("TD(0) max abs(V - V^pi)", ".3f"),
}
"""Summary entries a seed's row shows where its recipe reports them, and their format."""


WAITS = {
    "startup_s": ("start-up s", ".1f"),
    "first_frame_s": ("first logged frame s", ".1f"),
    "keypress_to_goal_s": ("keypress to goal s", ".1f"),
    "exit_s": ("summary to exit s", ".2f"),
    "keypress_to_exit_s": ("keypress to exit s", ".1f"),
    "imports_s": ("imports s", ".1f"),
    "eval_share": ("evaluations' share", ".0%"),
    "collect_s": ("collect s", ".1f"),
    "update_s": ("update s", ".1f"),
}
"""What the user waits for (``waits``), each seed's and its median over the seeds."""


class Run(NamedTuple):
    returncode: int
    peak_rss_mb: float
    """The largest resident set of the run's process and the children it waited for."""
    spawned: float
    """When the run's process was spawned, in seconds since the epoch."""
    ended: float
    """When it had exited (``wait4`` returned), in seconds since the epoch."""


def seed_record(
    seed: int,
    run_dir: Path,
    goal: float | None,
    returncode: int,
    *,
    recipe: str | None = None,
    peak_rss_mb: float | None = None,
    spawned: float | None = None,
    ended: float | None = None,
) -> dict[str, Any]:
    """What one seed's run directory says: time and frames to ``goal`` (None: no return goal),
    best and final eval, the summary's ``REPORTED`` entries and whether it meets the recipe's
    ``CRITERIA``; with ``spawned`` and ``ended`` (when its process started and when it had
    exited), the waits ``waits`` gives."""
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    metrics = read_metrics(run_dir) if run_dir.is_dir() else {}
    evals = metrics.get("eval/return_mean", [])
    reached = None if goal is None else next(((f, w) for f, w, v in evals if v >= goal), None)
    criteria = CRITERIA.get(recipe or "")
    reported = {key: summary[key] for key in REPORTED if summary.get(key) is not None}
    best = max(evals, key=lambda row: row[2], default=None)
    final = summary.get("final_eval_return", summary.get("eval_return_mean"))
    return {
        "seed": seed,
        "returncode": returncode,
        "frames": summary.get("frames"),
        "wall_time_s": summary.get("wall_time_s"),
        "fps": summary.get("fps"),
        "frames_to_goal": None if reached is None else int(reached[0]),
        "time_to_goal_s": None if reached is None else reached[1],
        "best_eval_return": None if best is None else best[2],
        "best_eval_frames": None if best is None else int(best[0]),
        "final_eval_return": final,
        "peak_rss_mb": peak_rss_mb,
        "reported": reported,
        "meets_criteria": None if criteria is None or not summary else criteria[1](summary),
        **waits(
            run_dir,
            summary,
            metrics,
            spawned,
            None if reached is None else reached[1],
            ended=ended,
        ),
    }


def waits(
    run_dir: Path,
    summary: dict[str, Any],
    metrics: dict[str, list[tuple[float, float, float]]],
    spawned: float | None,
    time_to_goal: float | None,
    *,
    ended: float | None = None,
) -> dict[str, float | None]:
    """What the user waited for, from the spawn of the run's process: ``startup_s`` to the
    run's clock (when its ``config.json`` was written), ``first_frame_s`` to the first logged
    row past frame 0, ``keypress_to_goal_s`` to the first evaluation at the goal,
    ``keypress_to_exit_s`` to the process's exit (the prompt back); ``exit_s``, from the
    summary (``summary.json`` written, the last thing a run does) to that exit; and the run's
    own split where its summary has it: ``imports_s`` (to the recipe's set-up), ``eval_share``
    (evaluation seconds over the training wall time), ``collect_s`` and ``update_s``."""
    config = run_dir / "config.json"
    startup = None
    if spawned is not None and config.is_file():
        startup = config.stat().st_mtime - spawned
    first = min(
        (wall for rows in metrics.values() for frames, wall, _ in rows if frames > 0),
        default=None,
    )
    wall, evaluating = summary.get("wall_time_s"), summary.get("time_eval_s")
    written = run_dir / "summary.json"
    exit_s = None
    if ended is not None and written.is_file():
        exit_s = ended - written.stat().st_mtime

    def after_start(seconds: float | None) -> float | None:
        return None if startup is None or seconds is None else startup + seconds

    return {
        "startup_s": startup,
        "first_frame_s": after_start(first),
        "keypress_to_goal_s": after_start(time_to_goal),
        "exit_s": exit_s,
        "keypress_to_exit_s": None if spawned is None or ended is None else ended - spawned,
        "imports_s": summary.get("startup_imports_s"),
        "eval_share": evaluating / wall if wall and evaluating is not None else None,
        "collect_s": summary.get("time_collect_s"),
        "update_s": summary.get("time_update_s"),
    }


def iqm_interval(scores: list[float], *, reps: int = BOOTSTRAP_REPS) -> tuple[float, float, float]:
    """Interquartile mean of ``scores`` (one per seed) and its 95% stratified bootstrap
    confidence interval, by rliable."""
    from rliable import library, metrics

    matrix = {"run": np.asarray(scores, dtype=np.float64).reshape(-1, 1)}
    point, interval = library.get_interval_estimates(
        matrix,
        lambda x: np.array([metrics.aggregate_iqm(x)]),
        reps=reps,
        random_state=np.random.RandomState(0),
    )
    low, high = interval["run"][:, 0]
    return float(point["run"][0]), float(low), float(high)


def summarize(
    records: list[dict[str, Any]],
    *,
    goal: float | None,
    within: float | None = None,
    reps: int = BOOTSTRAP_REPS,
) -> dict[str, Any]:
    """Over seeds: how many reached ``goal`` (and within ``within`` seconds), how many final
    policies hold it, the median and quartiles of the time to it, the IQM of the final return,
    and how many meet their recipe's ``CRITERIA`` where it has them."""
    n = len(records)
    times = sorted(r["time_to_goal_s"] for r in records if r["time_to_goal_s"] is not None)
    finals = [r["final_eval_return"] for r in records if r["final_eval_return"] is not None]
    held = 0 if goal is None else sum(1 for value in finals if value >= goal)
    out: dict[str, Any] = {
        "seeds": n,
        "goal": goal,
        "reached": len(times),
        "reached_fraction": len(times) / n,
        "final_holds": held,
        "final_holds_fraction": held / n,
        "time_to_goal_median_s": float(np.median(times)) if times else None,
        "time_to_goal_q25_s": float(np.percentile(times, 25)) if times else None,
        "time_to_goal_q75_s": float(np.percentile(times, 75)) if times else None,
        "failed_runs": sum(1 for r in records if r["returncode"] != 0),
        **{f"{key}_median": _median([r.get(key) for r in records]) for key in WAITS},
    }
    judged = [r["meets_criteria"] for r in records if "meets_criteria" in r]
    if any(value is not None for value in judged):
        out["meets_criteria"] = sum(1 for value in judged if value)
    if within is not None:
        fast = sum(1 for t in times if t <= within)
        out.update(
            {"within_s": within, "reached_within": fast, "reached_within_fraction": fast / n}
        )
    if finals:
        iqm, low, high = iqm_interval(finals, reps=reps)
        out.update({"final_iqm": iqm, "final_iqm_ci95": [low, high]})
    return out


def busy_core() -> subprocess.Popen:
    """A process spinning on the last CPU core (the whole core, for as long as it lives)."""
    cpu = (os.cpu_count() or 1) - 1
    code = f"import os\nif hasattr(os, 'sched_setaffinity'): os.sched_setaffinity(0, {{{cpu}}})\n"
    code += "while True: pass\n"
    return subprocess.Popen([sys.executable, "-c", code], start_new_session=True)


def run_seed(
    recipe: str, env: str, seed: int, extra: list[str], run_dir: Path, code: Path | None = None
) -> Run:
    """Run the recipe for one seed in its own process group (from the ``code`` tree if given);
    end the group on Ctrl-C."""
    tree = ROOT if code is None else code
    command = [
        sys.executable,
        str(tree / "recipes" / f"{recipe}.py"),
        "--env",
        env,
        "--seed",
        str(seed),
        "--log-dir",
        str(run_dir),
        "--no-progress",
        *extra,
    ]
    log = (run_dir.parent / f"{run_dir.name}.log").open("w")
    spawned = time.time()
    process = subprocess.Popen(
        command,
        cwd=tree,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=with_code(os.environ, code),
    )
    try:
        _, status, usage = os.wait4(process.pid, 0)
        ended = time.time()
        process.returncode = os.waitstatus_to_exitcode(status)
        return Run(process.returncode, usage.ru_maxrss / 1024, spawned, ended)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
        log.close()


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return (
        "-"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else format(value, spec)
    )


def markdown(result: dict[str, Any]) -> str:
    s, records = result["summary"], result["records"]
    title = f"{result['recipe']} on {result['env']}"
    judged = [] if s["goal"] is None else [f"goal: eval >= {s['goal']:g}"]
    if result["recipe"] in CRITERIA:
        judged.append(f"criteria: {CRITERIA[result['recipe']][0]}")
    columns = ["seeds"]
    if s["goal"] is not None:
        columns += ["reached goal", "final policy holds it"]
        if "within_s" in s:
            columns.append(f"reached within {s['within_s']:g} s")
        columns.append("time to goal, median [IQR] s")
    columns.append("final return IQM [95% CI]")
    if "meets_criteria" in s:
        columns.append("meets the criteria")
    lines = [
        f"# Seeds: {title}{' (loaded: one core busy)' if result['load'] else ''}",
        "",
        f"`{result['command']}` on {result['machine']}, {result['date']}. Each seed is "
        f"`{result['recipe_command']}` in a fresh process; {'; '.join(judged)}.",
        "",
        "| " + " | ".join(columns) + " |",
        "|" + " --- |" * len(columns),
    ]
    baseline = result.get("baseline")
    if baseline is not None:
        lines[-2] = "| code " + lines[-2]
        lines[-1] = "| --- " + lines[-1]
        lines.append("| this checkout " + _summary_row(s))
        lines.append(f"| {baseline} " + _summary_row(result["baseline_summary"]))
    else:
        lines.append(_summary_row(s))
    lines.append("")
    lines += _waits_table(result)
    if baseline is not None:
        lines += [_ratios(records, result["baseline_records"], baseline), ""]
    lines += _seed_table(records)
    if baseline is not None:
        lines += ["", f"At {baseline}:", "", *_seed_table(result["baseline_records"])]
    return "\n".join(lines) + "\n"


def _summary_row(s: dict[str, Any]) -> str:
    row = f"| {s['seeds']} |"
    if s["goal"] is not None:
        row += f" {s['reached']} / {s['seeds']} | {s['final_holds']} / {s['seeds']} |"
        if "within_s" in s:
            row += f" {s['reached_within']} / {s['seeds']} |"
        row += (
            f" {_fmt(s['time_to_goal_median_s'])} [{_fmt(s['time_to_goal_q25_s'])}, "
            f"{_fmt(s['time_to_goal_q75_s'])}] |"
        )
    if "final_iqm" in s:
        low, high = s["final_iqm_ci95"]
        row += f" {s['final_iqm']:.1f} [{low:.1f}, {high:.1f}] |"
    else:
        row += " - |"
    if "meets_criteria" in s:
        row += f" {s['meets_criteria']} / {s['seeds']} |"
    return row


def _waits_table(result: dict[str, Any]) -> list[str]:
    """The medians over the seeds of what the user waited for (``WAITS``) and of frames/s, a
    row per code version; nothing where no run reported them."""
    versions = [("this checkout", result["summary"], result["records"])]
    if result.get("baseline") is not None:
        versions.append(
            (result["baseline"], result["baseline_summary"], result["baseline_records"])
        )
    if all(s.get("startup_s_median") is None for _, s, _ in versions):
        return []
    header = ["code", *(label for label, _ in WAITS.values()), "frames/s"]
    lines = [
        "What the user waits for, from the spawn of the run's process (medians over the seeds; "
        "collect and update: one worker's seconds):",
        "",
        "| " + " | ".join(header) + " |",
        "|" + " --- |" * len(header),
    ]
    for name, summary, records in versions:
        cells = [name, *(_fmt(summary.get(f"{k}_median"), spec) for k, (_, spec) in WAITS.items())]
        cells.append(_fmt(_median([r["fps"] for r in records]), ",.0f"))
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None


def _ratios(records: list[dict[str, Any]], old: list[dict[str, Any]], baseline: str) -> str:
    """The medians of the per-seed ratios, this checkout's against ``baseline``'s."""
    pairs = list(zip(records, old, strict=False))

    def ratio(key: str, new_over_old: bool) -> float | None:
        values = [
            (a[key] / b[key] if new_over_old else b[key] / a[key])
            for a, b in pairs
            if a[key] and b[key]
        ]
        return _median(values)

    same = sum(1 for a, b in pairs if a["frames_to_goal"] == b["frames_to_goal"])
    return (
        f"Per seed, {baseline}'s figure over this checkout's, medians over {len(pairs)} seeds "
        f"(above 1: this checkout is faster): frames/s (this checkout's over {baseline}'s) "
        f"{_fmt(ratio('fps', True), '.2f')}, wall time {_fmt(ratio('wall_time_s', False), '.2f')}, "
        f"time to goal {_fmt(ratio('time_to_goal_s', False), '.2f')}, keypress to goal "
        f"{_fmt(ratio('keypress_to_goal_s', False), '.2f')}, keypress to the first logged frame "
        f"{_fmt(ratio('first_frame_s', False), '.2f')}, keypress to exit "
        f"{_fmt(ratio('keypress_to_exit_s', False), '.2f')}; the same frames to the goal "
        f"on {same} / {len(pairs)} seeds."
    )


def _seed_table(records: list[dict[str, Any]]) -> list[str]:
    reported = [key for key in REPORTED if any(key in r.get("reported", {}) for r in records)]
    columns = ["seed", "exit", "frames", "wall s", "frames/s", "time to goal s", "frames to goal"]
    columns += ["best eval", "at frames", "final eval", "peak RSS MB"]
    columns += ["start-up s", "keypress to goal s", "summary to exit s"]
    columns += [REPORTED[key][0] for key in reported]
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    for r in records:
        cells = [
            str(r["seed"]),
            str(r["returncode"]),
            _fmt(r["frames"], ","),
            _fmt(r["wall_time_s"]),
            _fmt(r["fps"], ",.0f"),
            _fmt(r["time_to_goal_s"]),
            _fmt(r["frames_to_goal"], ","),
            _fmt(r["best_eval_return"]),
            _fmt(r["best_eval_frames"], ","),
            _fmt(r["final_eval_return"]),
            _fmt(r.get("peak_rss_mb"), ".0f"),
            _fmt(r.get("startup_s")),
            _fmt(r.get("keypress_to_goal_s")),
            _fmt(r.get("exit_s"), ".2f"),
        ]
        cells += [_fmt(r.get("reported", {}).get(key), REPORTED[key][1]) for key in reported]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    given = list(argv)
    argv, extra = split_recipe_options(argv)
    parser = make_parser("seeds", __doc__)
    parser.add_argument("--recipe", default="a3c", choices=RECIPES, help="recipe to run")
    parser.add_argument("--env", default="cartpole-balance", choices=[*sorted(GOALS), "maze"])
    parser.add_argument("--seeds", type=int, default=10, help="how many seeds (default 10)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--load", action="store_true", help="keep one core busy throughout")
    parser.add_argument(
        "--goal",
        type=float,
        default=None,
        help="eval return to reach (default: the env's goal; the maze has none, its recipes "
        "are judged by CRITERIA)",
    )
    parser.add_argument("--within", type=float, default=None, help="also count goals in S s")
    parser.add_argument(
        "--reps", type=int, default=BOOTSTRAP_REPS, help="bootstrap resamples of the interval"
    )
    parser.add_argument("--tag", default=None, help="suffix of the result files' names")
    parser.add_argument("--out-dir", type=Path, default=RESULTS, help="where results go")
    parser.add_argument("--runs-dir", type=Path, default=None, help="keep the run directories here")
    parser.add_argument(
        "--baseline", default=None, help="also run each seed with the code at this git revision"
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.tag is not None and not args.tag.replace("-", "").replace("_", "").isalnum():
        parser.error(f"--tag must be letters, digits, - and _, got {args.tag!r}")
    if args.baseline is not None and not is_revision(args.baseline):
        parser.error(f"--baseline must be a git revision of {ROOT}, got {args.baseline!r}")
    goal = GOALS.get(args.env) if args.goal is None else args.goal
    if goal is None and args.recipe not in CRITERIA:
        parser.error(
            f"--env {args.env} has no return goal and {args.recipe} no criteria: give --goal"
        )
    name = f"seeds-{args.recipe}-{args.env}{'-load' if args.load else ''}"
    name += f"-{args.tag}" if args.tag else ""
    if args.baseline is not None:
        name += "-vs-" + "".join(c if c.isalnum() or c in "-_" else "-" for c in args.baseline)
    recipe_command = shlex.join(
        ["python", f"recipes/{args.recipe}.py", "--env", args.env, "--seed", "S", *extra]
    )
    records: list[dict[str, Any]] = []
    baseline_records: list[dict[str, Any]] = []
    result: dict[str, Any] = {
        "recipe": args.recipe,
        "env": args.env,
        "load": args.load,
        "extra_options": extra,
        "command": shlex.join(["python", "benchmarks/seeds.py", *given]),
        "recipe_command": recipe_command,
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
        "records": records,
    }
    if args.baseline is not None:
        result.update({"baseline": args.baseline, "baseline_records": baseline_records})
    args.out_dir.mkdir(parents=True, exist_ok=True)

    def write() -> str:
        result["summary"] = summarize(records, goal=goal, within=args.within, reps=args.reps)
        if baseline_records:
            result["baseline_summary"] = summarize(
                baseline_records, goal=goal, within=args.within, reps=args.reps
            )
        text = markdown(result)
        (args.out_dir / f"{name}.md").write_text(text)
        (args.out_dir / f"{name}.json").write_text(json.dumps(result, indent=2))
        return text

    signal.signal(signal.SIGTERM, raise_interrupt)
    load = busy_core() if args.load else None
    try:
        with (
            runs_folder(args.runs_dir, "rlpipe-seeds-") as scratch,
            baseline_tree(args.baseline) as tree,
        ):
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                versions: list[tuple[str, Path | None, list[dict[str, Any]]]] = [
                    ("", None, records)
                ]
                if tree is not None:
                    versions.append(("-baseline", tree, baseline_records))
                    if seed % 2:
                        versions.reverse()
                for suffix, code_tree, kept in versions:
                    run_dir = scratch / f"seed{seed}{suffix}"
                    run = run_seed(args.recipe, args.env, seed, extra, run_dir, code_tree)
                    if run.returncode != 0:
                        tail = (scratch / f"{run_dir.name}.log").read_text()[-2000:]
                        print(
                            f"{run_dir.name} exited with {run.returncode}:\n{tail}",
                            file=sys.stderr,
                        )
                    kept.append(
                        seed_record(
                            seed,
                            run_dir,
                            goal,
                            run.returncode,
                            recipe=args.recipe,
                            peak_rss_mb=run.peak_rss_mb,
                            spawned=run.spawned,
                            ended=run.ended,
                        )
                    )
                record = records[-1]
                write()
                best, final = record["best_eval_return"], record["final_eval_return"]
                meets = record["meets_criteria"]
                print(
                    f"seed {seed}: goal at {_fmt(record['time_to_goal_s'])} s, "
                    f"best {_fmt(best)}, final {_fmt(final)}"
                    + ("" if meets is None else f", meets the criteria: {meets}"),
                    flush=True,
                )
    finally:
        if load is not None:
            load.kill()
            load.wait()
    if not records:
        return 1
    print(write())
    return 0


if __name__ == "__main__":
    sys.exit(main())
