"""Learning curves of one or more runs, drawn to a PNG.

    python -m rlpipe.plot runs/a3c-cartpole-balance-* --out curves.png
    python -m rlpipe.plot RUN_DIR --keys eval/return_mean train/staleness --x wall_time_s

Reads each run directory's ``metrics.csv`` (rows of ``frames, wall_time_s, key, value``) and draws
one panel per metric key, one line per run; on the ``eval/return_mean`` panel a star marks each
run's best evaluation (the policy its ``best.pt`` holds).
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

DEFAULT_KEYS = ("eval/return_mean", "train/episode_return")
BEST_KEY = "eval/return_mean"


def read_metrics(run_dir: Path) -> dict[str, list[tuple[float, float, float]]]:
    """``{key: [(frames, wall_time_s, value), ...]}`` from ``run_dir/metrics.csv``."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise ValueError(
            f"{run_dir}: no metrics.csv (is it a run directory written with --logger csv?)"
        )
    series: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            series[row["key"]].append(
                (float(row["frames"]), float(row["wall_time_s"]), float(row["value"]))
            )
    return dict(series)


def best_evaluation(
    series: dict[str, list[tuple[float, float, float]]],
) -> tuple[float, float, float] | None:
    """The ``(frames, wall_time_s, return)`` of a run's best ``eval/return_mean`` (the first of
    equal ones), or None if it has none."""
    points = series.get(BEST_KEY, [])
    return max(points, key=lambda p: p[2]) if points else None


def plot(
    run_dirs: list[Path], *, keys: tuple[str, ...] = DEFAULT_KEYS, x: str = "frames", out: Path
) -> Path:
    """Draw ``keys`` of every run against ``x`` (``frames`` or ``wall_time_s``) into ``out``."""
    if x not in ("frames", "wall_time_s"):
        raise ValueError(f"x must be 'frames' or 'wall_time_s', got {x!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {run_dir: read_metrics(run_dir) for run_dir in run_dirs}
    missing = [k for k in keys if not any(k in series for series in runs.values())]
    if missing:
        known = sorted({k for series in runs.values() for k in series})
        raise ValueError(f"no run has metric(s) {missing}; known: {', '.join(known)}")
    figure, axes = plt.subplots(len(keys), 1, figsize=(7, 3 * len(keys)), squeeze=False)
    column = 0 if x == "frames" else 1
    for ax, key in zip(axes[:, 0], keys, strict=True):
        for run_dir, series in runs.items():
            points = series.get(key, [])
            (line,) = ax.plot(
                [p[column] for p in points], [p[2] for p in points], label=run_dir.name
            )
            best = best_evaluation(series) if key == BEST_KEY else None
            if best is not None:
                ax.plot(best[column], best[2], "*", markersize=12, color=line.get_color())
                ax.annotate(
                    f"best {best[2]:.4g}",
                    (best[column], best[2]),
                    fontsize=8,
                    textcoords="offset points",
                    xytext=(4, 4),
                )
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(x)
    axes[0, 0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rlpipe.plot",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS), help="metric keys")
    parser.add_argument("--x", default="frames", choices=["frames", "wall_time_s"])
    parser.add_argument("--out", type=Path, default=Path("curves.png"), help="PNG to write")
    args = parser.parse_args(argv)
    try:
        path = plot(args.runs, keys=tuple(args.keys), x=args.x, out=args.out)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
