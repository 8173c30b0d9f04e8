"""A3C wall time, throughput and memory on this machine.

Runs ``recipes/a3c.py`` (mode hogwild) and ``recipes/ga3c.py`` (mode collector: A3C's update on
one learner fed by collector workers) with their defaults (cartpole-balance) for each worker
count, as a subprocess, sampling the resident (RSS) and proportional (PSS) memory of the main
process and of each worker every 0.5 s; then the synchronous ``recipes/a2c.py`` (one process) on
the same budget, evaluation period and action repeat. Prints a table and writes
``results/a3c.md`` and ``results/a3c.json``.

    python benchmarks/a3c.py
    python benchmarks/a3c.py --workers 2 --modes hogwild --no-a2c --keep  # other rows kept
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._processes import worker_pids  # noqa: E402
from benchmarks._runs import with_code  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass
class Options:
    modes: list[str] = field(default_factory=lambda: ["collector", "hogwild"])
    """hogwild (recipes/a3c.py), collector (recipes/ga3c.py)."""
    workers: list[int] = field(default_factory=lambda: [1, 2])
    """Worker counts to run."""
    total_frames: int | None = None
    """Frames per run (default: the A3C recipe's default)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds of the runs with the default worker count (one per CPU core, at least 2) and of
    a2c; the other rows run the first seed only."""
    keep: bool = False
    """Keep the rows of results/a3c.json that this invocation does not rerun."""
    a2c: bool = True
    """Also run the synchronous a2c.py on the same budget."""
    out_dir: Path = RESULTS
    """Where a3c.md and a3c.json are written."""


def _kib(path: Path, field_name: str) -> int:
    try:
        for line in path.read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def _sample(pid: int, peaks: dict[str, Any], done: threading.Event) -> None:
    while not done.wait(0.5):
        main_rss = _kib(Path(f"/proc/{pid}/status"), "VmRSS")
        main_pss = _kib(Path(f"/proc/{pid}/smaps_rollup"), "Pss")
        workers = worker_pids(pid)
        rss = [_kib(Path(f"/proc/{w}/status"), "VmRSS") for w in workers]
        pss = [_kib(Path(f"/proc/{w}/smaps_rollup"), "Pss") for w in workers]
        peaks["main_rss"] = max(peaks["main_rss"], main_rss)
        peaks["main_pss"] = max(peaks["main_pss"], main_pss)
        peaks["worker_rss"] = max([peaks["worker_rss"], *rss])
        peaks["worker_pss"] = max([peaks["worker_pss"], *pss])
        peaks["total_rss"] = max(peaks["total_rss"], main_rss + sum(rss))
        peaks["total_pss"] = max(peaks["total_pss"], main_pss + sum(pss))


def load_a3c_default(name: str) -> Any:
    """A default of ``recipes/a3c.py``'s options."""
    sys.path.insert(0, str(ROOT))
    from recipes.a3c import ENV_DEFAULTS
    from recipes.a3c import Options as A3COptions

    if name == "action_repeat":
        return ENV_DEFAULTS["cartpole"]["action_repeat"]
    default = A3COptions.__dataclass_fields__[name]
    return default.default_factory() if callable(default.default_factory) else default.default


def run_one(
    mode: str,
    workers: int,
    total_frames: int | None,
    *,
    seed: int = 0,
    extra: tuple[str, ...] = (),
) -> dict[str, Any]:
    """One run of the recipe (``mode`` a2c: ``a2c.py``) as a subprocess; ``extra`` options are
    appended to its command line."""
    log_dir = Path(tempfile.mkdtemp(prefix=f"a3c-{mode}-{workers}-"))
    if mode == "a2c":
        frames = total_frames or load_a3c_default("total_frames")
        command = [sys.executable, str(ROOT / "recipes" / "a2c.py"), "--total-frames", str(frames)]
        command += ["--eval-every", str(load_a3c_default("eval_every"))]
        command += ["--action-repeat", str(load_a3c_default("action_repeat"))]
    else:
        script = {"collector": "ga3c.py", "hogwild": "a3c.py"}[mode]
        command = [sys.executable, str(ROOT / "recipes" / script)]
        command += ["--workers", str(workers)]
        if total_frames is not None:
            command += ["--total-frames", str(total_frames)]
    command += ["--seed", str(seed), "--log-dir", str(log_dir), "--no-progress", *extra]
    peaks = dict.fromkeys(
        ("main_rss", "main_pss", "worker_rss", "worker_pss", "total_rss", "total_pss"), 0
    )
    done = threading.Event()
    start = time.perf_counter()
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=with_code(os.environ),
    )
    sampler = threading.Thread(target=_sample, args=(process.pid, peaks, done), daemon=True)
    sampler.start()
    _, stderr = process.communicate()
    done.set()
    sampler.join()
    if process.returncode != 0:
        raise RuntimeError(f"{mode} with {workers} workers failed:\n{stderr[-2000:]}")
    summary = json.loads((log_dir / "summary.json").read_text())
    evals = [
        line.split(",")
        for line in (log_dir / "metrics.csv").read_text().splitlines()
        if ",eval/return_mean," in line
    ]
    return {
        "mode": mode,
        "workers": workers,
        "seed": seed,
        "frames": summary["frames"],
        "updates": summary["updates"],
        "wall_time_s": summary["wall_time_s"],
        "process_time_s": time.perf_counter() - start,
        "fps": summary["fps"],
        "updates_per_s": summary["updates"] / summary["wall_time_s"],
        "time_to_eval_950_s": summary["time_to_goal_s"],
        "final_eval_return": summary["final_eval_return"],
        "eval_curve": [(int(f), float(t), float(v)) for f, t, _, v in evals],
        **{f"peak_{k}_mb": v / 1024 for k, v in peaks.items()},
    }


def table(records: list[dict[str, Any]]) -> str:
    head = (
        "| mode | workers | seed | frames | wall s | frames/s | updates/s | "
        "time to eval >= 950 (s) | final eval | peak RSS main / worker / total (MB) | "
        "peak PSS total (MB) |"
    )
    lines = [head, "| --- " * 11 + "|"]
    for r in records:
        t950 = f"{r['time_to_eval_950_s']:.1f}" if r["time_to_eval_950_s"] else "not reached"
        lines.append(
            f"| {r['mode']} | {r['workers']} | {r['seed']} | {r['frames']:,} | "
            f"{r['wall_time_s']:.1f} | "
            f"{r['fps']:,.0f} | {r['updates_per_s']:.0f} | {t950} | "
            f"{r['final_eval_return']:.1f} | {r['peak_main_rss_mb']:.0f} / "
            f"{r['peak_worker_rss_mb']:.0f} / {r['peak_total_rss_mb']:.0f} | "
            f"{r['peak_total_pss_mb']:.0f} |"
        )
    return "\n".join(lines)


def main(cfg: Options) -> list[dict[str, Any]]:
    bad = [m for m in cfg.modes if m not in ("collector", "hogwild")]
    if bad or any(w < 1 for w in cfg.workers):
        raise SystemExit(
            f"error: --modes must be collector/hogwild and --workers >= 1, got "
            f"{cfg.modes} {cfg.workers}"
        )
    records = []
    default_workers = load_a3c_default("workers")
    for mode in cfg.modes:
        for workers in cfg.workers:
            for seed in cfg.seeds if workers == default_workers else cfg.seeds[:1]:
                record = run_one(mode, workers, cfg.total_frames, seed=seed)
                records.append(record)
                print(
                    f"{mode} x{workers} seed {seed}: {record['fps']:,.0f} frames/s, eval "
                    f"{record['final_eval_return']:.1f}, 950 at {record['time_to_eval_950_s']}",
                    flush=True,
                )
    if cfg.a2c:
        for seed in cfg.seeds:
            record = run_one("a2c", 1, cfg.total_frames, seed=seed)
            records.append(record)
            print(
                f"a2c seed {seed}: {record['fps']:,.0f} frames/s, 950 at "
                f"{record['time_to_eval_950_s']}",
                flush=True,
            )
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    previous = cfg.out_dir / "a3c.json"
    if cfg.keep and previous.is_file():
        rerun = {(r["mode"], r["workers"], r["seed"]) for r in records}
        kept = [
            r
            for r in json.loads(previous.read_text())
            if (r["mode"], r["workers"], r.get("seed", 0)) not in rerun
        ]
        records = sorted(
            kept + records, key=lambda r: (r["mode"] == "a2c", r["mode"], r["workers"], r["seed"])
        )
    (cfg.out_dir / "a3c.json").write_text(json.dumps(records, indent=2))
    text = table(records)
    (cfg.out_dir / "a3c.md").write_text(
        "# A3C on cartpole-balance (recipe defaults), this 2-core machine\n\n"
        "`python benchmarks/a3c.py`. Wall time counts from the recipe's start (workers' start-up "
        "included); memory is sampled every 0.5 s. The a2c row is `recipes/a2c.py` (one process, "
        "its own defaults) on A3C's budget, evaluation period and action repeat. Frames are the "
        f"agent's steps, {load_a3c_default('action_repeat')} control steps of the simulator "
        "each.\n\n" + text + "\n"
    )
    print(text)
    return records


if __name__ == "__main__":
    main(tyro.cli(Options, description=__doc__))
