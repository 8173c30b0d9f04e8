"""Fault benchmark: the default A3C run while its workers are killed, then stopped by SIGINT;
or (``--fault learner``) its learner SIGKILLed, then the run resumed from its checkpoint.

    python benchmarks/faults.py                       # 10 runs of each mode
    python benchmarks/faults.py --mode hogwild --runs 3
    python benchmarks/faults.py --runs 2 -- --workers 4
    python benchmarks/faults.py --fault learner       # 10 learner kills of each mode

Each run starts ``python recipes/a3c.py --mode M --seed S --max-restarts 1000 --total-frames
2000000`` (plus the options after ``--``) in a process group of its own, with SIGINT at its
default. Once the run has logged its first frames, every ``--kill-every`` seconds (5) a killer
SIGKILLs one of its worker processes, chosen at random (each kill's moment and frame count go into
the JSON); once an evaluation has reached 950 and at least ``--min-kills`` (6) kills are done, the
kills stop and it sends SIGINT at a random moment within the next ``--kill-every`` seconds, once
the run has logged frames past its last kill. ``--max-restarts`` is raised from its default 3 so
that the kills do not end the run, and the budget from its default 400k frames so that the run
lasts until the SIGINT (a run on a 2-core machine spends its 400k frames in about 50 s, before 6
kills and a SIGINT after 950 are sure to have come; the budget only moves the learning-rate
cooldown of its last 25% later).

A run passes when:
- it kept going after every kill (frames were logged after the kill's moment),
- an evaluation reached 950,
- it exited with status 0 within ``--stop-within`` seconds (10) of the SIGINT,
- its ``checkpoint.pt`` loads (``rlpipe.runs.load_run``) and its ``summary.json`` says
  ``interrupted``,
- no process of its group, worker or forkserver, is left 5 s after it has exited.

With ``--fault learner`` each run starts the same command with ``--checkpoint-every 25000``;
at a random moment within ``--kill-every`` seconds of its first checkpoint the learner's own
process (not its group) is SIGKILLed, as the kernel's OOM killer would end it, and the run's
processes still alive 0, 1, 2 and 5 s later are counted. Then ``--resume`` from its
``checkpoint.pt`` starts it again, in the same directory; once the resumed run has logged an
evaluation >= 950 it gets SIGINT. A learner run passes when:
- no process of the killed run is left 5 s after the kill,
- the resumed run went on from the checkpoint's frames and an evaluation reached 950,
- it exited with status 0 within ``--stop-within`` seconds of the SIGINT, and no process of it
  was left at that moment.

Writes ``benchmarks/results/faults.md`` and ``.json`` (``faults-learner.*`` for the learner
fault), anew after every run. Runs of both modes alternate, so a change of the machine's load
during the benchmark falls on both.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import shlex
import signal
import subprocess
import sys
import time
from argparse import Namespace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

from benchmarks._runs import machine, runs_folder, split_recipe_options, with_code  # noqa: E402
from benchmarks._runs import parser as make_parser  # noqa: E402
from rlpipe.config import GOALS  # noqa: E402
from rlpipe.processes import alive, group_members, kill_group, start_group, worker_pids  # noqa: E402
from rlpipe.trainer import raise_interrupt  # noqa: E402

GOAL = GOALS["cartpole-balance"]
MODES = ("collector", "hogwild")
FAULT_BUDGET = 2_000_000


class MetricsTail:
    """A run's ``metrics.csv`` read as it grows: the last logged frame count and the best
    evaluation so far, from the lines added since the last call (so polling stays cheap)."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset = path, 0
        self.frames, self.best = 0, -math.inf

    def update(self) -> tuple[int, float]:
        try:
            with open(self.path, "rb") as handle:
                handle.seek(self.offset)
                chunk = handle.read()
        except FileNotFoundError:
            return self.frames, self.best
        # Bytes, not text: csv writes "\r\n", which text mode reads as one character.
        complete = chunk[: chunk.rfind(b"\n") + 1]
        self.offset += len(complete)
        for line in complete.decode().splitlines():
            fields = line.split(",")
            if len(fields) != 4 or not fields[0].isdigit():
                continue
            self.frames = max(self.frames, int(fields[0]))
            if fields[2] == "eval/return_mean":
                self.best = max(self.best, float(fields[3]))
        return self.frames, self.best


def command_line(pid: int) -> str:
    """``pid`` and the start of its command line, for the report of a process left running."""
    try:
        words = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return f"{pid} (gone)"
    return f"{pid} ({' '.join(w.decode(errors='replace') for w in words)[:120]})"


def loadable(run_dir: Path) -> str:
    """ "" if the run's checkpoint loads with ``rlpipe.runs.load_run``, else why not."""
    from rlpipe.runs import load_run

    try:
        load_run(run_dir)
    except Exception as error:  # any failure to load is the finding
        return f"{type(error).__name__}: {error}"
    return ""


def interrupt(process: subprocess.Popen[Any], stop_within: float) -> float | None:
    """SIGINT ``process`` and wait up to ``stop_within`` + 20 s: the seconds it took to exit, or
    None if it is still running."""
    sent = time.monotonic()
    process.send_signal(signal.SIGINT)
    with contextlib.suppress(subprocess.TimeoutExpired):
        process.wait(timeout=stop_within + 20)
    return None if process.poll() is None else time.monotonic() - sent


def exit_status(process: subprocess.Popen[Any]) -> int | str:
    """``process``'s exit status, once its group is SIGKILLed if it is still running."""
    code = process.poll()
    if code is None:
        kill_group(process.pid)
        process.wait()
        return "none (killed by the benchmark)"
    return code


A3C = str(ROOT / "recipes" / "a3c.py")


def a3c_options(mode: str, seed: int, run_dir: Path, extra: list[str], *more: str) -> list[str]:
    """The ``recipes/a3c.py`` options of a run: ``mode``, ``seed``, the fault budget, ``more``,
    logging to ``run_dir``, then the user's ``extra`` options."""
    return [
        *("--mode", mode, "--seed", str(seed), "--total-frames", str(FAULT_BUDGET), *more),
        *("--log-dir", str(run_dir), "--no-progress", *extra),
    ]


def fault_run(
    mode: str, seed: int, run_dir: Path, extra: list[str], limits: Namespace, rng: random.Random
) -> dict[str, Any]:
    """One run of ``recipes/a3c.py`` under the killer; what happened, and whether it passed.
    ``limits``: the parsed ``--kill-every``, ``--min-kills``, ``--stop-within``, ``--timeout``."""
    kill_every, min_kills = limits.kill_every, limits.min_kills
    stop_within, timeout = limits.stop_within, limits.timeout
    options = a3c_options(mode, seed, run_dir, extra, "--max-restarts", "1000")
    command = [sys.executable, A3C, *options]
    log = open(run_dir.with_suffix(".log"), "w")  # noqa: SIM115 - closed in the finally below
    process = start_group(command, stdout=log, stderr=log, env=with_code(os.environ))
    start = time.monotonic()
    tail = MetricsTail(run_dir / "metrics.csv")
    kills: list[dict[str, Any]] = []
    seen: set[int] = set()
    reached_at: float | None = None
    sigint_at: float | None = None
    next_kill: float | None = None
    stopped_s: float | None = None
    failures: list[str] = []
    try:
        while process.poll() is None:
            now = time.monotonic()
            if now - start > timeout:
                failures.append(f"still running after {timeout:.0f} s")
                break
            workers = worker_pids(process.pid)
            seen.update(workers)
            frames, best = tail.update()
            if reached_at is None and best >= GOAL:
                reached_at = now
            went_on = not kills or frames > kills[-1]["frames"]
            if next_kill is None and frames > 0:
                next_kill = now + kill_every
            if sigint_at is None and reached_at is not None and len(kills) >= min_kills:
                sigint_at = now + rng.uniform(0.0, kill_every)
            if sigint_at is not None and now >= sigint_at and went_on:
                stopped_s = interrupt(process, stop_within)
                break
            if sigint_at is None and next_kill is not None and now >= next_kill and workers:
                victim = rng.choice(workers)
                os.kill(victim, signal.SIGKILL)
                kills.append({"at_s": round(now - start, 2), "pid": victim, "frames": frames})
                next_kill = now + kill_every
            time.sleep(0.1)
    finally:
        code = exit_status(process)
        log.close()
    deadline = time.monotonic() + 5.0
    while True:
        left = sorted({*group_members(process.pid), *(pid for pid in seen if alive(pid))})
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    left_commands = [command_line(pid) for pid in left]
    kill_group(process.pid)
    frames, best = tail.update()
    config = run_dir / "config.json"
    total = json.loads(config.read_text())["total_frames"] if config.is_file() else math.inf
    during = [kill for kill in kills if kill["frames"] < total]
    after = [kill["frames"] for kill in during[1:]] + [frames]
    kept_going = all(later > kill["frames"] for kill, later in zip(during, after, strict=True))
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    checkpoint_error = loadable(run_dir) if (run_dir / "checkpoint.pt").is_file() else "missing"
    if len(kills) < min_kills:
        failures.append(f"only {len(kills)} kills")
    if not kept_going:
        failures.append("no frames after a kill")
    if reached_at is None:
        failures.append(f"never reached {GOAL:.0f}")
    if sigint_at is None:
        failures.append(f"ended (exit {code}) before the SIGINT")
    elif stopped_s is None or stopped_s > stop_within or code != 0:
        failures.append(f"SIGINT: exit {code} after {stopped_s} s")
    if checkpoint_error:
        failures.append(f"checkpoint: {checkpoint_error}")
    if not summary.get("interrupted"):
        failures.append("summary.json missing or not interrupted")
    if left:
        failures.append(f"processes left: {', '.join(left_commands)}")
    return {
        "mode": mode,
        "seed": seed,
        "kills": len(kills),
        "kill_log": kills,
        "worker_restarts": summary.get("worker_restarts"),
        "frames": frames,
        "best_eval_return": best if math.isfinite(best) else None,
        "time_to_goal_s": None if reached_at is None else round(reached_at - start, 1),
        "stop_s": None if stopped_s is None else round(stopped_s, 2),
        "returncode": code,
        "passed": not failures,
        "failures": failures,
    }


CENSUS_AT_S = (0.0, 1.0, 2.0, 5.0)
"""When the processes left after a learner's death or exit are counted, in seconds."""


def census(pgid: int, since: float, pids: set[int]) -> dict[str, int]:
    """How many processes of group ``pgid`` (or of ``pids``, which may have left the group)
    are alive ``CENSUS_AT_S`` seconds after the monotonic moment ``since``."""
    counts = {}
    for at in CENSUS_AT_S:
        time.sleep(max(0.0, since + at - time.monotonic()))
        counts[f"{at:g}"] = len({*group_members(pgid), *(pid for pid in pids if alive(pid))})
    return counts


def learner_fault_run(
    mode: str, seed: int, run_dir: Path, extra: list[str], limits: Namespace, rng: random.Random
) -> dict[str, Any]:
    """One run of ``recipes/a3c.py`` whose learner is SIGKILLed, then resumed to 950
    (``limits`` as ``fault_run``'s)."""
    kill_every, stop_within, timeout = limits.kill_every, limits.stop_within, limits.timeout
    options = a3c_options(mode, seed, run_dir, extra, "--checkpoint-every", "25000")
    failures: list[str] = []
    tail = MetricsTail(run_dir / "metrics.csv")
    log = open(run_dir.with_suffix(".log"), "w")  # noqa: SIM115 - closed in the finally below
    first = start_group(
        [sys.executable, A3C, *options], stdout=log, stderr=log, env=with_code(os.environ)
    )
    start = time.monotonic()
    killed_at_frames: int | None = None
    after_kill: dict[str, int] = {}
    try:
        kill_at: float | None = None
        seen: set[int] = set()
        while first.poll() is None and time.monotonic() - start < timeout:
            seen.update(worker_pids(first.pid))
            if kill_at is None and (run_dir / "checkpoint.pt").is_file():
                kill_at = time.monotonic() + rng.uniform(0.0, kill_every)
            if kill_at is not None and time.monotonic() >= kill_at:
                killed_at_frames = tail.update()[0]
                first.kill()
                first.wait()
                after_kill = census(first.pid, time.monotonic(), seen)
                break
            time.sleep(0.1)
    finally:
        exit_status(first)
        kill_group(first.pid)
        log.close()
    if killed_at_frames is None:
        failures.append("the learner was not killed (no checkpoint, or it ended first)")
    elif after_kill.get("5", 1):
        failures.append(f"processes left after the learner's SIGKILL: {after_kill}")
    resumed = _resume_to_goal(
        A3C, options, run_dir, failures, stop_within=stop_within, timeout=timeout
    )
    return {
        "fault": "learner",
        "mode": mode,
        "seed": seed,
        "killed_at_frames": killed_at_frames,
        "alive_after_kill": after_kill,
        **resumed,
        "passed": not failures,
        "failures": failures,
    }


def _resume_to_goal(
    script: str,
    options: list[str],
    run_dir: Path,
    failures: list[str],
    *,
    stop_within: float,
    timeout: float,
) -> dict[str, Any]:
    """``--resume`` the run in ``run_dir`` until it logs an evaluation >= the goal, then SIGINT
    it; what it did (its failures appended to ``failures``)."""
    checkpoint = run_dir / "checkpoint.pt"
    if not checkpoint.is_file():
        failures.append("no checkpoint to resume from")
        return {}
    import torch

    checkpoint_frames = int(torch.load(checkpoint, weights_only=True)["frames"])
    tail = MetricsTail(run_dir / "metrics.csv")
    tail.update()
    tail.best, tail.frames = -math.inf, 0
    with open(run_dir.with_suffix(".resumed.log"), "w") as log:
        process = start_group(
            [sys.executable, script, *options, "--resume", str(checkpoint)],
            stdout=log,
            stderr=log,
            env=with_code(os.environ),
        )
        start = time.monotonic()
        first_frames: int | None = None
        stopped_s: float | None = None
        at_exit: dict[str, int] = {}
        try:
            while process.poll() is None and time.monotonic() - start < timeout:
                frames, best = tail.update()
                if first_frames is None and frames:
                    first_frames = frames
                if best >= GOAL:
                    stopped_s = interrupt(process, stop_within)
                    if stopped_s is not None:
                        at_exit = census(process.pid, time.monotonic(), set())
                    break
                time.sleep(0.1)
        finally:
            code = exit_status(process)
            kill_group(process.pid)
    frames, best = tail.update()
    if first_frames is None or first_frames < checkpoint_frames or frames <= checkpoint_frames:
        failures.append(
            f"the resumed run did not go on from its checkpoint's {checkpoint_frames} frames "
            f"(it logged {first_frames} to {frames})"
        )
    if best < GOAL:
        failures.append(f"the resumed run never reached {GOAL:.0f}")
    if stopped_s is None or stopped_s > stop_within or code != 0:
        failures.append(f"SIGINT to the resumed run: exit {code} after {stopped_s} s")
    if at_exit.get("0", 0):
        failures.append(f"processes left when the resumed run exited: {at_exit}")
    return {
        "checkpoint_frames": checkpoint_frames,
        "resumed_first_frames": first_frames,
        "resumed_frames": frames,
        "resumed_best_eval_return": best if math.isfinite(best) else None,
        "resumed_stop_s": None if stopped_s is None else round(stopped_s, 2),
        "resumed_returncode": code,
        "alive_after_exit": at_exit,
    }


def heading(result: dict[str, Any], title: str, what: str) -> list[str]:
    """A result page's first lines: its title, then the command, machine and date, and ``what``
    the benchmark did."""
    ran = f"`{result['command']}` on {result['machine']}, {result['date']}."
    return [f"# Fault benchmark: {title}", "", f"{ran} {what}", ""]


def learner_markdown(result: dict[str, Any]) -> str:
    lines = heading(
        result,
        "A3C's learner SIGKILLed, then resumed from its checkpoint",
        f"The learner's process SIGKILLed within {result['kill_every_s']:g} s of its first "
        "checkpoint; processes of the run alive 0, 1, 2 and 5 s after; then `--resume` until an "
        f"evaluation reached {GOAL:.0f}, SIGINT, and the processes alive 0, 1, 2 and 5 s after "
        "its exit.",
    )
    lines += [
        "| mode | runs | passed | alive 0 / 1 / 2 / 5 s after the kill (max over runs) "
        "| alive 0 / 1 / 2 / 5 s after the resumed run's exit (max) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for mode in MODES:
        runs = [r for r in result["records"] if r["mode"] == mode]
        if not runs:
            continue
        kills, exits = (
            " / ".join(str(max(r[key].get(f"{at:g}", -1) for r in runs)) for at in CENSUS_AT_S)
            for key in ("alive_after_kill", "alive_after_exit")
        )
        passed = sum(r["passed"] for r in runs)
        lines.append(f"| {mode} | {len(runs)} | {passed} / {len(runs)} | {kills} | {exits} |")
    lines += [
        "",
        "| mode | seed | killed at frames | alive after kill | checkpoint frames "
        "| resumed run's first logged frames | resumed best eval | stopped in s | exit "
        "| alive after exit | passed | why not |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["records"]:
        best = r.get("resumed_best_eval_return")
        lines.append(
            f"| {r['mode']} | {r['seed']} | {r['killed_at_frames']} | "
            f"{r['alive_after_kill']} | {r.get('checkpoint_frames')} | "
            f"{r.get('resumed_first_frames')} | "
            f"{'-' if best is None else f'{best:.1f}'} | {r.get('resumed_stop_s')} | "
            f"{r.get('resumed_returncode')} | {r.get('alive_after_exit')} | "
            f"{'yes' if r['passed'] else 'no'} | {'; '.join(r['failures'])} |"
        )
    return "\n".join(lines) + "\n"


def markdown(result: dict[str, Any]) -> str:
    lines = heading(
        result,
        "A3C under worker kills, then SIGINT",
        f"A worker SIGKILLed every {result['kill_every_s']:g} s from the run's first logged "
        f"frames, SIGINT once an evaluation reached {GOAL:.0f} and at least "
        f"{result['min_kills']} kills were done.",
    )
    lines += [
        "| mode | runs | passed |",
        "| --- | --- | --- |",
    ]
    for mode in MODES:
        runs = [r for r in result["records"] if r["mode"] == mode]
        if runs:
            lines.append(
                f"| {mode} | {len(runs)} | {sum(r['passed'] for r in runs)} / {len(runs)} |"
            )
    lines += [
        "",
        "| mode | seed | kills | restarts | frames | best eval | goal at s | stopped in s | exit "
        "| passed | why not |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["records"]:
        best = "-" if r["best_eval_return"] is None else f"{r['best_eval_return']:.1f}"
        lines.append(
            f"| {r['mode']} | {r['seed']} | {r['kills']} | {r['worker_restarts']} | "
            f"{r['frames']:,} | {best} | {r['time_to_goal_s']} | {r['stop_s']} | "
            f"{r['returncode']} | {'yes' if r['passed'] else 'no'} | {'; '.join(r['failures'])} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    given = list(argv)
    argv, extra = split_recipe_options(argv)
    parser = make_parser("faults", __doc__)
    parser.add_argument(
        "--fault",
        choices=("workers", "learner"),
        default="workers",
        help="workers: SIGKILL a worker every --kill-every s, then SIGINT (default); learner: "
        "SIGKILL the learner, then resume",
    )
    parser.add_argument("--mode", choices=(*MODES, "both"), default="both", help="A3C's mode")
    parser.add_argument("--runs", type=int, default=10, help="runs per mode (default 10)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--kill-every", type=float, default=5.0, help="seconds between kills")
    parser.add_argument("--min-kills", type=int, default=6, help="kills before the SIGINT")
    parser.add_argument(
        "--stop-within", type=float, default=10.0, help="seconds a run may take to stop"
    )
    parser.add_argument(
        "--timeout", type=float, default=900.0, help="seconds before a run is killed as hung"
    )
    parser.add_argument("--out-dir", type=Path, default=RESULTS, help="where results go")
    parser.add_argument("--runs-dir", type=Path, default=None, help="keep the run directories here")
    args = parser.parse_args(argv)
    for name in ("runs", "min_kills"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("kill_every", "stop_within", "timeout"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    modes = MODES if args.mode == "both" else (args.mode,)
    records: list[dict[str, Any]] = []
    result: dict[str, Any] = {
        "command": shlex.join(["python", "benchmarks/faults.py", *given]),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
        "kill_every_s": args.kill_every,
        "min_kills": args.min_kills,
        "stop_within_s": args.stop_within,
        "records": records,
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)

    name = "faults" if args.fault == "workers" else "faults-learner"

    def write() -> str:
        text = markdown(result) if args.fault == "workers" else learner_markdown(result)
        (args.out_dir / f"{name}.md").write_text(text)
        (args.out_dir / f"{name}.json").write_text(json.dumps(result, indent=2))
        return text

    signal.signal(signal.SIGTERM, raise_interrupt)
    rng = random.Random(0)
    run = fault_run if args.fault == "workers" else learner_fault_run
    with runs_folder(args.runs_dir, "rlpipe-faults-") as scratch:
        for seed in range(args.first_seed, args.first_seed + args.runs):
            for mode in modes:
                run_dir = scratch / f"{args.fault}-{mode}-seed{seed}"
                record = run(mode, seed, run_dir, extra, args, rng)
                what = (
                    f"{record['kills']} kills"
                    if args.fault == "workers"
                    else f"learner killed at {record['killed_at_frames']} frames"
                )
                records.append(record)
                write()
                verdict = (
                    "passed" if record["passed"] else "failed: " + "; ".join(record["failures"])
                )
                print(f"{mode} seed {seed}: {what}, {verdict}", flush=True)
    print(write())
    return 0 if all(r["passed"] for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
