"""GA3C (A3C's update on one learner fed by collector workers) on this machine's processes and on
a local Ray instance.

Two measurements, each printed as a table and written to ``results/distributed.md`` and
``results/distributed.json``:

1. Training: ``recipes/ga3c.py`` with its defaults (cartpole-balance, 2 workers)
   with ``--collector-backend process`` and ``ray``, one fresh process per run and seed: frames
   per second and wall time to eval >= 950 (Ray's start-up included in the wall time).
2. Transport: the per-batch cost of getting a worker's batch (16 cart-poles x 8 steps, the
   recipe's default) to the learner, without learning. One worker; the time per batch a
   consumer sees minus the time the same collection takes in-process (TorchRL's ``Collector``
   in the consumer's own process), and the cost of one weight push (``update_policy_weights_``).

    python benchmarks/distributed.py
    python benchmarks/distributed.py --seeds 0 --batches 300
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._runs import machine  # noqa: E402
from benchmarks.a3c import run_one  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"

# The benchmark's local Ray instance binds to 127.0.0.1, not to the machine's network address.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")


@dataclass
class Options:
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds of the training runs, for each backend."""
    total_frames: int | None = None
    """Frames per training run (default: the A3C recipe's default)."""
    batches: int = 500
    """Batches timed per backend in the transport measurement (after 50 warm-up batches)."""
    backends: list[str] = field(default_factory=lambda: ["process", "ray"])
    """Collector backends to compare."""
    out_dir: Path = RESULTS
    """Where distributed.md and distributed.json are written."""


def transport(backend: str, batches: int) -> dict[str, float]:
    """Seconds per batch seen by a consumer that does nothing else, and per weight push."""
    from torchrl.collectors import Collector

    from recipes import a3c, ga3c
    from rlpipe.collectors.factory import async_collector
    from rlpipe.collectors.ray import ray_collector
    from rlpipe.models import VersionedPolicy

    torch.set_num_threads(1)
    cfg = ga3c.Options(collector_backend=backend, workers=1)
    model = a3c.ActorCritic(a3c.make_worker_env(cfg, 0), cfg.hidden)
    policy = VersionedPolicy(model)
    frames = cfg.envs_per_worker * cfg.t_max
    env_fns = [functools.partial(a3c.make_worker_env, cfg, 0)]
    collector: Any
    if backend == "ray":
        collector = ray_collector(
            cfg,
            env_fns,
            policy,
            frames_per_batch=frames,
            total_frames=10**12,
            sync=False,
            update_after_each_batch=False,
        )
    elif backend == "process":
        collector = async_collector(env_fns, policy, frames_per_batch=frames, total_frames=-1)
    else:
        collector = Collector(
            env_fns[0](),
            policy,
            frames_per_batch=frames,
            total_frames=-1,
            auto_register_policy_transforms=False,
        )
    try:
        iterator = iter(collector)
        for _ in range(50):
            next(iterator)
        start = time.perf_counter()
        for _ in range(batches):
            next(iterator)
        per_batch = (time.perf_counter() - start) / batches
        push = float("nan")
        if backend != "in-process":
            start = time.perf_counter()
            for _ in range(50):
                collector.update_policy_weights_()
            push = (time.perf_counter() - start) / 50
    finally:
        collector.shutdown()
    return {"backend": backend, "s_per_batch": per_batch, "frames": frames, "s_per_push": push}


def main(cfg: Options) -> dict[str, Any]:
    bad = [b for b in cfg.backends if b not in ("process", "ray")]
    if bad:
        raise SystemExit(f"error: --backends must be process and/or ray, got {bad}")
    runs = []
    for backend in cfg.backends:
        for seed in cfg.seeds:
            record = run_one(
                "collector",
                2,
                cfg.total_frames,
                seed=seed,
                extra=("--collector-backend", backend),
            )
            record["backend"] = backend
            runs.append(record)
            print(
                f"{backend} seed {seed}: {record['fps']:,.0f} frames/s, eval "
                f"{record['final_eval_return']:.1f}, 950 at {record['time_to_eval_950_s']}",
                flush=True,
            )
    local = transport("in-process", cfg.batches)
    moves = [transport(backend, cfg.batches) for backend in cfg.backends]
    for move in moves:
        move["overhead_s_per_batch"] = move["s_per_batch"] - local["s_per_batch"]
    results = {"training": runs, "transport": [local, *moves]}
    text = tables(results)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    (cfg.out_dir / "distributed.json").write_text(json.dumps(results, indent=2))
    (cfg.out_dir / "distributed.md").write_text(header(runs) + text + "\n")
    print(text)
    return results


def header(runs: list[dict[str, Any]]) -> str:
    """The page's title and its first paragraph: the command, the machine, the date and, with
    both backends run, the medians of their frames/s and the ratio."""
    medians = {
        backend: statistics.median(r["fps"] for r in runs if r["backend"] == backend)
        for backend in sorted({r["backend"] for r in runs})
    }
    ratio = ""
    if {"ray", "process"} <= set(medians):
        ratio = (
            f"; medians: Ray {medians['ray']:,.0f} / process {medians['process']:,.0f} frames/s "
            f"= {medians['ray'] / medians['process']:.2f}x"
        )
    return (
        "# GA3C: process vs Ray backend, this 2-core machine\n\n"
        f"`python benchmarks/distributed.py` on {machine()}, {time.strftime('%Y-%m-%d')}{ratio}: "
        "a local Ray instance (2 CPUs) started by each run; "
        "wall time counts from the recipe's start (Ray's and the workers' start-up included). "
        "Peak memory of Ray runs is the driver's only (Ray's actors are not its children).\n\n"
    )


def tables(results: dict[str, Any]) -> str:
    lines = [
        "| backend | seed | frames | wall s | frames/s | updates/s | time to eval >= 950 (s) | "
        "final eval |",
        "| --- " * 8 + "|",
    ]
    for r in results["training"]:
        t950 = f"{r['time_to_eval_950_s']:.1f}" if r["time_to_eval_950_s"] else "not reached"
        lines.append(
            f"| {r['backend']} | {r['seed']} | {r['frames']:,} | {r['wall_time_s']:.1f} | "
            f"{r['fps']:,.0f} | {r['updates_per_s']:.0f} | {t950} | "
            f"{r['final_eval_return']:.1f} |"
        )
    lines += [
        "",
        "| collection | frames per batch | ms per batch | transport overhead ms per batch | "
        "ms per weight push |",
        "| --- " * 5 + "|",
    ]
    for t in results["transport"]:
        overhead, push = t.get("overhead_s_per_batch"), t["s_per_push"]
        lines.append(
            f"| {t['backend']} | {t['frames']} | {1000 * t['s_per_batch']:.2f} | "
            f"{'-' if overhead is None else f'{1000 * overhead:.2f}'} | "
            f"{'-' if push != push else f'{1000 * push:.2f}'} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main(tyro.cli(Options, description=__doc__))
