"""The main job's evaluations (``recipes/a3c.py`` on cartpole-balance, its defaults), in one
process, their blocks taking turns:

- a periodic evaluation: ``--eval-episodes`` envs on one MuJoCo thread, as the learner runs it
  beside the workers;
- the final evaluation: ``--final-eval-episodes`` envs on one thread, and on
  ``rlpipe.evaluation.final_threads`` of them, as it runs once the workers have stopped.

Each row gives the median over ``--repeats`` blocks of the seconds per evaluation; the final
evaluation's two rows also their ratio. The actor is A3C's at its initialisation (an
evaluation's cost does not depend on its weights: every episode runs to the time limit).

    python benchmarks/evaluation.py
    python benchmarks/evaluation.py --repeats 3 --min-time 1

Writes ``results/evaluation.md`` and ``results/evaluation.json``.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._runs import machine, per_call, timed_blocks  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def measure(repeats: int, min_time: float) -> tuple[list[dict[str, object]], int]:
    """Each evaluation's median seconds (``rows``) and the final evaluation's threads."""
    import torch

    from recipes import a3c
    from rlpipe.config import with_env_defaults
    from rlpipe.evaluation import evaluate, final_threads
    from rlpipe.models import ActorCritic, fast_policy
    from rlpipe.run_envs import episode_limit, make_eval_env

    torch.set_num_threads(1)
    cfg = with_env_defaults(a3c.Options(), a3c.ENV_DEFAULTS)
    limit, final = episode_limit(cfg), cfg.final_eval_episodes
    threads = final_threads(final)
    cases = {
        f"periodic ({cfg.eval_episodes} episodes, 1 thread)": (cfg.eval_episodes, 1),
        f"final ({final} episodes, 1 thread)": (final, 1),
        f"final ({final} episodes, {threads} threads)": (final, threads),
    }
    envs = {name: make_eval_env(cfg, n, threads=t) for name, (n, t) in cases.items()}
    policy = fast_policy(ActorCritic(envs[next(iter(cases))], cfg.hidden, cfg.init).actor)
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, env in envs.items():
            times[name].append(
                per_call(lambda env=env: evaluate(policy, env, max_steps=limit), min_time)
            )
    rows = [
        {"evaluation": name, "episodes": n, "threads": t, "seconds": statistics.median(times[name])}
        for name, (n, t) in cases.items()
    ]
    return rows, threads


def markdown(rows: list[dict[str, object]], command: str) -> str:
    one, many = float(rows[1]["seconds"]), float(rows[2]["seconds"])  # type: ignore[arg-type]
    lines = [
        "# The main job's evaluations",
        "",
        f"`{command}` on {machine()}, {time.strftime('%Y-%m-%d')}, one torch thread; the "
        "median over the blocks of the seconds per evaluation.",
        "",
        "| evaluation | s |",
        "| --- | --- |",
        *(f"| {r['evaluation']} | {float(r['seconds']):.3f} |" for r in rows),  # type: ignore[arg-type]
        "",
        f"The final evaluation on {rows[2]['threads']} threads: {one / many:.2f}x as fast as on "
        "one.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = timed_blocks("evaluation", __doc__, argv, min_time=1.0, out_dir=RESULTS)
    rows, threads = measure(args.repeats, args.min_time)
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/evaluation.py", *given])
    text = markdown(rows, command)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "evaluation.md").write_text(text)
    payload = {"command": command, "machine": machine(), "final_threads": threads, "rows": rows}
    (args.out_dir / "evaluation.json").write_text(json.dumps(payload, indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
