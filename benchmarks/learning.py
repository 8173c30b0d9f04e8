"""Learning benchmark: every recipe's default run, each in a fresh process, against its goal.

    python benchmarks/learning.py                     # everything (about 20 minutes here)
    python benchmarks/learning.py --only ppo a2c      # some recipes (the others' rows are kept)
    python benchmarks/learning.py --seeds 0 1 2       # seeds of the timed cart-pole runs

Writes ``benchmarks/results/learning.md`` (tables) and ``learning.json`` (every summary). A run
is the recipe's ``main`` with its default options but ``--env``, ``--seed`` and the run
directory; the child process reports its summary and its peak resident memory
(``ru_maxrss``). The DQN buffer line builds the default buffer at 1M transitions and measures
its storage.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

from benchmarks._runs import with_code  # noqa: E402
from rlpipe.config import GOALS as RETURN_GOALS  # noqa: E402

DQN_BALANCE_GOAL = 900.0
"""DQN's goal on cartpole-balance, below the env's 950 (its seed count: ``seeds.py --recipe dqn
--goal 900``)."""

GOALS: list[dict] = [
    {"recipe": "ppo", "env": "cartpole-balance", "seconds": 30, "timed": True},
    {"recipe": "a2c", "env": "cartpole-balance", "seconds": 30, "timed": True},
    {"recipe": "dqn", "env": "cartpole-balance", "return": DQN_BALANCE_GOAL},
    {"recipe": "ppo", "env": "cartpole-swingup", "seconds": 120},
    {"recipe": "ppo", "env": "CartPole-v1", "seconds": 7, "timed": True},
    {"recipe": "a2c", "env": "CartPole-v1", "seconds": 7, "timed": True},
    {"recipe": "dqn", "env": "CartPole-v1"},
    {"recipe": "reinforce", "env": "CartPole-v1"},
    {"recipe": "q_learning", "env": "maze", "q_error": 0.05, "optimal": True},
    {"recipe": "sarsa", "env": "maze", "optimal": True},
    {"recipe": "td_evaluation", "env": "maze", "v_error": 0.05},
]
# A cart-pole row's return goal is its env's in rlpipe.config.GOALS unless the row names its own.
for _goal in GOALS:
    if _goal["env"] in RETURN_GOALS:
        _goal.setdefault("return", RETURN_GOALS[_goal["env"]])


def run_one(recipe: str, env: str, seed: int, log_dir: str) -> None:
    """In the child: run the recipe's main with its defaults; print summary and peak RSS."""
    sys.path.insert(0, str(ROOT))
    module = importlib.import_module(f"recipes.{recipe}")
    cfg = module.Options(env=env, seed=seed, no_progress=True, log_dir=Path(log_dir))
    summary = module.main(cfg)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps({**summary, "peak_rss_mb": peak_mb}))


def measure(goal: dict, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as log_dir:
        command = [
            sys.executable,
            __file__,
            "--child",
            goal["recipe"],
            goal["env"],
            str(seed),
            log_dir,
        ]
        start = time.perf_counter()
        result = subprocess.run(
            command, capture_output=True, text=True, cwd=ROOT, env=with_code(os.environ)
        )
        elapsed = time.perf_counter() - start
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    if result.returncode != 0 or not lines:
        raise RuntimeError(f"{goal['recipe']} on {goal['env']} failed:\n{result.stderr[-3000:]}")
    summary = json.loads(lines[-1][len("RESULT ") :])
    summary["process_s"] = elapsed
    summary["seed"] = seed
    summary["met"] = met(goal, summary)
    return summary


def met(goal: dict, summary: dict) -> bool:
    ok = True
    if "return" in goal:
        ok &= (summary["final_eval_return"] or 0.0) >= goal["return"]
    if "seconds" in goal:
        reached = summary.get("time_to_goal_s")
        ok &= reached is not None and reached <= goal["seconds"]
    if "q_error" in goal:
        ok &= summary["max_abs_q_error"] <= goal["q_error"]
    if goal.get("optimal"):
        ok &= summary["greedy_optimal"] == 1.0
    if "v_error" in goal:
        ok &= max(summary["mc_max_abs_error"], summary["td0_max_abs_error"]) <= goal["v_error"]
    return bool(ok)


def goal_text(goal: dict) -> str:
    parts = []
    if "return" in goal:
        parts.append(f"eval >= {goal['return']:g}")
    if "seconds" in goal:
        parts.append(f"within {goal['seconds']} s")
    if "q_error" in goal:
        parts.append(f"max abs(Q - Q*) <= {goal['q_error']}")
    if goal.get("optimal"):
        parts.append("greedy optimal")
    if "v_error" in goal:
        parts.append(f"max abs(V - V^pi) <= {goal['v_error']} (MC and TD)")
    return ", ".join(parts)


def result_text(summary: dict) -> str:
    if "mc_max_abs_error" in summary:
        return f"MC {summary['mc_max_abs_error']:.3f}, TD(0) {summary['td0_max_abs_error']:.3f}"
    text = f"{summary['final_eval_return']:.1f}"
    if "max_abs_q_error" in summary:
        optimal = "optimal" if summary["greedy_optimal"] == 1.0 else "not optimal"
        text += f"; max abs(Q - Q*) {summary['max_abs_q_error']:.2g}, {optimal}"
    return text


def dqn_buffer() -> dict:
    """Storage of the default DQN buffer at 1M cart-pole transitions."""
    sys.path.insert(0, str(ROOT))
    import envs

    dqn = importlib.import_module("recipes.dqn")
    cfg = dqn.Options(buffer_size=1_000_000)
    with tempfile.TemporaryDirectory() as scratch:
        buffer = dqn.make_buffer(cfg, Path(scratch))
        env = envs.make_env("cartpole-balance", num_envs=8, seed=0, discrete_actions=3)
        buffer.extend(dqn.transitions(env.rollout(4, break_when_any_done=False)))
        per = dqn.bytes_per_transition(buffer)
        fields = {
            ".".join(
                key if isinstance(key, tuple) else (key,)
            ): f"{value.dtype} {list(value.shape[1:])}"
            for key, value in buffer.storage[0:1].items(True, True)
        }
    return {"bytes_per_transition": per, "mb_per_million": per * 1e6 / 2**20, "fields": fields}


def write(results: list[dict], buffer: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Learning benchmark",
        "",
        f"`python benchmarks/learning.py` on {platform.machine()}, {os.cpu_count()} CPUs, "
        f"{time.strftime('%Y-%m-%d')}. Every run uses the recipe's defaults (only --env and "
        "--seed set), one fresh process each; wall time includes evaluations.",
        "",
        "| recipe | env | seed | goal | frames | wall s | result | time to goal s | met | "
        "peak RSS MB |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for entry in results:
        goal, s = entry["goal"], entry["summary"]
        reached = s.get("time_to_goal_s")
        lines.append(
            f"| {goal['recipe']} | {goal['env']} | {s['seed']} | {goal_text(goal)} | "
            f"{s['frames']:,} | {s['wall_time_s']:.1f} | {result_text(s)} | "
            f"{'-' if reached is None else f'{reached:.1f}'} | {'yes' if s['met'] else 'NO'} | "
            f"{s['peak_rss_mb']:.0f} |"
        )
    lines += [
        "",
        f"DQN replay buffer: {buffer['bytes_per_transition']:.0f} bytes per cart-pole transition, "
        f"{buffer['mb_per_million']:.1f} MiB for 1M transitions (goal: at most 128 bytes). "
        "A transition holds: " + ", ".join(f"`{k}` {v}" for k, v in buffer["fields"].items()) + ".",
        "",
    ]
    (RESULTS / "learning.md").write_text("\n".join(lines))
    (RESULTS / "learning.json").write_text(
        json.dumps({"runs": results, "dqn_buffer": buffer}, indent=2)
    )
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--only", nargs="+", help="recipes to run (default: all)")
    parser.add_argument(
        "--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds of the timed runs"
    )
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        recipe, env, seed, log_dir = args.child
        run_one(recipe, env, int(seed), log_dir)
        return
    results = []
    if args.only and (RESULTS / "learning.json").is_file():
        kept = json.loads((RESULTS / "learning.json").read_text())["runs"]
        results = [r for r in kept if r["goal"]["recipe"] not in args.only]
    for goal in GOALS:
        if args.only and goal["recipe"] not in args.only:
            continue
        for seed in args.seeds if goal.get("timed") else args.seeds[:1]:
            summary = measure(goal, seed)
            results.append({"goal": goal, "summary": summary})
            print(
                f"{goal['recipe']:>13} {goal['env']:<17} seed {seed}: {result_text(summary)} "
                f"in {summary['wall_time_s']:.1f} s (goal time "
                f"{summary.get('time_to_goal_s')}), met: {summary['met']}",
                flush=True,
            )
    order = [(g["recipe"], g["env"]) for g in GOALS]
    results.sort(key=lambda r: order.index((r["goal"]["recipe"], r["goal"]["env"])))
    write(results, dqn_buffer())


if __name__ == "__main__":
    main()
