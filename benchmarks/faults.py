"""Fault benchmark: the default A3C run while processes of it are killed, then stopped by
SIGINT; or its loop raising an unexpected error, or its learner SIGKILLed, then resumed.

    python benchmarks/faults.py                       # 10 runs of each recipe, workers killed
    python benchmarks/faults.py --fault forkserver    # the forkserver, then its replacement
    python benchmarks/faults.py --fault random        # any process below the learner, 5 times
    python benchmarks/faults.py --fault exception     # an error raised in the loop, then resume
    python benchmarks/faults.py --fault learner       # the learner SIGKILLed, then resume
    python benchmarks/faults.py --mode hogwild --runs 3 -- --workers 4

Each run starts ``python recipes/a3c.py --seed S --max-restarts 1000 --total-frames 2000000``
(``--mode hogwild``; ``--mode collector`` runs ``recipes/ga3c.py``, A3C's update on one learner
fed by collector workers) plus the options after ``--``, in a process group of its own, with
SIGINT at its default. ``--max-restarts`` is raised from its default so that the kills do not
end the run, and the budget so that the run lasts until the SIGINT (it only moves the
learning-rate cooldown of the last 25% later).

Kill faults (``workers``, ``random``, ``forkserver``; see ``Killer`` for which process dies
when; each kill's moment, frame count and victim go into the JSON): once an evaluation has
reached 950 and the kills are done, the benchmark sends SIGINT at a random moment within the
next ``--kill-every`` seconds, once the run has logged frames past its last kill. A run passes
when:
- it kept going after the kills (frames were logged after the last one),
- an evaluation reached 950,
- it exited with status 0 within ``--stop-within`` seconds (10) of the SIGINT,
- its ``checkpoint.pt`` loads (``rlpipe.runs.load_run``) and its ``summary.json`` says
  ``interrupted``,
- no process of its group, worker or forkserver, is left 5 s after it has exited.

``--fault exception``: the run's ``Trainer.step`` raises a ``RuntimeError`` at a random frame
count (``INJECT``). It passes when the run exits nonzero with the error as the one line of its
stderr, leaves a loadable ``checkpoint.pt``, ``summary.json`` with the error and
``traceback.txt``, and ``--resume RUN_DIR`` goes on from the checkpoint to 950 and stops on
SIGINT as above.

``--fault learner``: each run starts with ``--checkpoint-every 25000``; at a random moment
within ``--kill-every`` seconds of its first checkpoint the learner's own process (not its
group) is SIGKILLed, as the kernel's OOM killer would end it, and the run's processes still
alive 0, 1, 2 and 5 s later are counted. Then ``--resume`` from its ``checkpoint.pt`` starts it
again, in the same directory; once the resumed run has logged an evaluation >= 950 it gets
SIGINT. A learner run passes when:
- no process of the killed run is left 5 s after the kill,
- the resumed run went on from the checkpoint's frames and an evaluation reached 950,
- it exited with status 0 within ``--stop-within`` seconds of the SIGINT, and no process of it
  was left at that moment.

Writes ``benchmarks/results/faults.md`` and ``.json`` (``faults-FAULT.*`` for the other
faults), anew after every run. Runs of both modes alternate, so a change of the machine's load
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

from benchmarks import _processes as processes  # noqa: E402
from benchmarks._runs import machine, runs_folder, split_recipe_options, with_code  # noqa: E402
from benchmarks._runs import parser as make_parser  # noqa: E402
from rlpipe.config import GOALS  # noqa: E402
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
        processes.kill_group(process.pid)
        process.wait()
        return "none (killed by the benchmark)"
    return code


SCRIPTS = {
    "collector": str(ROOT / "recipes" / "ga3c.py"),
    "hogwild": str(ROOT / "recipes" / "a3c.py"),
}
"""The recipe each ``--mode`` runs: A3C's workers collect for one learner, or each updates."""


def a3c_options(seed: int, run_dir: Path, extra: list[str], *more: str) -> list[str]:
    """The recipe's options of a run: ``seed``, the fault budget, ``more``, logging to
    ``run_dir``, then the user's ``extra`` options."""
    return [
        *("--seed", str(seed), "--total-frames", str(FAULT_BUDGET), *more),
        *("--log-dir", str(run_dir), "--no-progress", *extra),
    ]


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid``: its children, theirs, and so on."""
    found, queue = [], processes.child_pids(pid)
    while queue:
        child = queue.pop()
        if processes.alive(child):
            found.append(child)
        queue.extend(processes.child_pids(child))
    return found


class Killer:
    """When, and which process of a run, the benchmark SIGKILLs.

    - ``workers``: one of the run's workers every ``--kill-every`` s from its first logged
      frames, ``--kills`` times (6);
    - ``random``: any process below the learner (a worker, the forkserver, the evaluation
      worker, the resource tracker), every 4 to 8 s, ``--kills`` times (5);
    - ``forkserver``: the forkserver ``--kill-every`` s after the first logged frames, then the
      forkserver started in its place, 0.1 to 1 s after it appears (during the restart).
    """

    def __init__(self, fault: str, kills: int, kill_every: float, rng: random.Random) -> None:
        self.fault, self.kills, self.kill_every, self.rng = fault, kills, kill_every, rng
        self.next_at: float | None = None
        self.done_pids: set[int] = set()
        self.new_server: tuple[int, float] | None = None

    def _wait(self, now: float) -> float:
        if self.fault == "random":
            return now + self.rng.uniform(4.0, 8.0)
        return now + self.kill_every

    def victim(self, now: float, learner: int, frames: int, count: int) -> int | None:
        """The process to kill at monotonic moment ``now`` (after ``count`` kills), or None."""
        if count >= self.kills or frames == 0:
            return None
        if self.next_at is None:
            self.next_at = self._wait(now)
        if self.fault == "forkserver" and count == 1:
            server = processes.forkserver_pid(learner)
            if server is None or server in self.done_pids:
                return None
            if self.new_server is None or self.new_server[0] != server:
                self.new_server = (server, now + self.rng.uniform(0.1, 1.0))
            return server if now >= self.new_server[1] else None
        if now < self.next_at:
            return None
        self.next_at = self._wait(now)
        if self.fault == "forkserver":
            candidates = [pid for pid in [processes.forkserver_pid(learner)] if pid is not None]
        elif self.fault == "random":
            candidates = descendants(learner)
        else:
            candidates = processes.worker_pids(learner)
        return self.rng.choice(candidates) if candidates else None


def fault_run(
    mode: str, seed: int, run_dir: Path, extra: list[str], limits: Namespace, rng: random.Random
) -> dict[str, Any]:
    """One run of ``recipes/a3c.py`` under the ``Killer`` of ``limits.fault``; what happened,
    and whether it passed. ``limits``: the parsed ``--kill-every``, ``--kills``,
    ``--stop-within``, ``--timeout``."""
    stop_within, timeout = limits.stop_within, limits.timeout
    killer = Killer(limits.fault, limits.kills, limits.kill_every, rng)
    options = a3c_options(seed, run_dir, extra, "--max-restarts", "1000")
    command = [sys.executable, SCRIPTS[mode], *options]
    log = open(run_dir.with_suffix(".log"), "w")  # noqa: SIM115 - closed in the finally below
    process = processes.start_group(command, stdout=log, stderr=log, env=with_code(os.environ))
    start = time.monotonic()
    tail = MetricsTail(run_dir / "metrics.csv")
    kills: list[dict[str, Any]] = []
    seen: set[int] = set()
    reached_at: float | None = None
    sigint_at: float | None = None
    stopped_s: float | None = None
    failures: list[str] = []
    try:
        while process.poll() is None:
            now = time.monotonic()
            if now - start > timeout:
                failures.append(f"still running after {timeout:.0f} s")
                break
            seen.update(descendants(process.pid))
            frames, best = tail.update()
            if reached_at is None and best >= GOAL:
                reached_at = now
            went_on = not kills or frames > kills[-1]["frames"]
            if sigint_at is None and reached_at is not None and len(kills) >= killer.kills:
                sigint_at = now + rng.uniform(0.0, limits.kill_every)
            if sigint_at is not None and now >= sigint_at and went_on:
                stopped_s = interrupt(process, stop_within)
                break
            victim = None if sigint_at else killer.victim(now, process.pid, frames, len(kills))
            if victim is not None:
                what, role = command_line(victim), role_of(victim, process.pid)
                os.kill(victim, signal.SIGKILL)
                killer.done_pids.add(victim)
                kills.append(
                    {
                        **{"at_s": round(now - start, 2), "pid": victim, "frames": frames},
                        **{"what": what, "role": role},
                    }
                )
            time.sleep(0.05)
    finally:
        code = exit_status(process)
        log.close()
    deadline = time.monotonic() + 5.0
    while True:
        left = sorted(
            {*processes.group_members(process.pid), *(pid for pid in seen if processes.alive(pid))}
        )
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    left_commands = [command_line(pid) for pid in left]
    processes.kill_group(process.pid)
    frames, best = tail.update()
    config = run_dir / "config.json"
    total = json.loads(config.read_text())["total_frames"] if config.is_file() else math.inf
    during = [kill for kill in kills if kill["frames"] < total]
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    checkpoint_error = loadable(run_dir) if (run_dir / "checkpoint.pt").is_file() else "missing"
    if len(kills) < killer.kills:
        failures.append(f"only {len(kills)} kills")
    if during and frames <= during[-1]["frames"]:
        failures.append("no frames after the last kill")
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
        "fault": limits.fault,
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


INJECT = """
import runpy, sys
script, at = sys.argv[1], int(sys.argv[2])
sys.argv = [script, *sys.argv[3:]]
sys.path.insert(0, script.rsplit("/", 1)[0])
from rlpipe.trainer import Trainer
step = Trainer.step
def faulty_step(self, *args, **kwargs):
    step(self, *args, **kwargs)
    if self.frames >= at:
        raise RuntimeError(f"fault injected by benchmarks/faults.py at frame {self.frames}")
Trainer.step = faulty_step
runpy.run_path(script, run_name="__main__")
"""
"""``python -c INJECT SCRIPT FRAMES OPTIONS...`` runs the recipe ``SCRIPT`` with a
``Trainer.step`` that raises a ``RuntimeError`` once the run has counted ``FRAMES`` frames."""


def exception_run(
    mode: str, seed: int, run_dir: Path, extra: list[str], limits: Namespace, rng: random.Random
) -> dict[str, Any]:
    """One run of ``recipes/a3c.py`` whose loop raises an unexpected ``RuntimeError`` at a random
    frame count, then ``--resume``d to the goal (``limits`` as ``fault_run``'s)."""
    at = rng.randrange(20_000, 120_000)
    options = a3c_options(seed, run_dir, extra, "--checkpoint-every", "200000")
    failures: list[str] = []
    with open(run_dir.with_suffix(".log"), "w") as log:
        first = processes.start_group(
            [sys.executable, "-c", INJECT, SCRIPTS[mode], str(at), *options],
            stdout=log,
            stderr=subprocess.PIPE,
            env=with_code(os.environ),
            text=True,
        )
        try:
            _, stderr = first.communicate(timeout=limits.timeout)
        except subprocess.TimeoutExpired:
            stderr = ""
            failures.append(f"still running after {limits.timeout:.0f} s")
        finally:
            code = exit_status(first)
            processes.kill_group(first.pid)
    lines = [line for line in stderr.splitlines() if line.strip()]
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    checkpoint_error = loadable(run_dir) if (run_dir / "checkpoint.pt").is_file() else "missing"
    if code == 0:
        failures.append("exit status 0")
    if len(lines) != 1 or "fault injected" not in lines[0]:
        failures.append(f"stderr is {len(lines)} lines, not the error in one")
    if "fault injected" not in str(summary.get("error")):
        failures.append("summary.json has no error")
    if not (run_dir / "traceback.txt").is_file():
        failures.append("no traceback.txt")
    if checkpoint_error:
        failures.append(f"checkpoint: {checkpoint_error}")
    resumed = _resume_to_goal(
        SCRIPTS[mode],
        options,
        run_dir,
        failures,
        stop_within=limits.stop_within,
        timeout=limits.timeout,
        resume=run_dir,
    )
    return {
        "fault": "exception",
        "mode": mode,
        "seed": seed,
        "raised_at_frames": at,
        "returncode": code,
        "stderr": lines[-3:],
        **resumed,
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
        counts[f"{at:g}"] = len(
            {*processes.group_members(pgid), *(pid for pid in pids if processes.alive(pid))}
        )
    return counts


def learner_fault_run(
    mode: str, seed: int, run_dir: Path, extra: list[str], limits: Namespace, rng: random.Random
) -> dict[str, Any]:
    """One run of ``recipes/a3c.py`` whose learner is SIGKILLed, then resumed to 950
    (``limits`` as ``fault_run``'s)."""
    kill_every, stop_within, timeout = limits.kill_every, limits.stop_within, limits.timeout
    options = a3c_options(seed, run_dir, extra, "--checkpoint-every", "25000")
    failures: list[str] = []
    tail = MetricsTail(run_dir / "metrics.csv")
    log = open(run_dir.with_suffix(".log"), "w")  # noqa: SIM115 - closed in the finally below
    first = processes.start_group(
        [sys.executable, SCRIPTS[mode], *options], stdout=log, stderr=log, env=with_code(os.environ)
    )
    start = time.monotonic()
    killed_at_frames: int | None = None
    after_kill: dict[str, int] = {}
    try:
        kill_at: float | None = None
        seen: set[int] = set()
        while first.poll() is None and time.monotonic() - start < timeout:
            seen.update(processes.worker_pids(first.pid))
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
        processes.kill_group(first.pid)
        log.close()
    if killed_at_frames is None:
        failures.append("the learner was not killed (no checkpoint, or it ended first)")
    elif after_kill.get("5", 1):
        failures.append(f"processes left after the learner's SIGKILL: {after_kill}")
    resumed = _resume_to_goal(
        SCRIPTS[mode], options, run_dir, failures, stop_within=stop_within, timeout=timeout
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
    resume: Path | None = None,
) -> dict[str, Any]:
    """``--resume`` the run in ``run_dir`` (``--resume resume``, default its checkpoint file)
    until it logs an evaluation >= the goal, then SIGINT it; what it did (its failures appended
    to ``failures``)."""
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
        process = processes.start_group(
            [sys.executable, script, *options, "--resume", str(resume or checkpoint)],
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
            processes.kill_group(process.pid)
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


KILLS = {
    "workers": "one of its workers SIGKILLed every {every:g} s from its first logged frames, "
    "{kills} times",
    "random": "a random process below the learner (worker, forkserver, evaluation worker, "
    "resource tracker) SIGKILLed every 4 to 8 s, {kills} times",
    "forkserver": "its forkserver SIGKILLed {every:g} s after its first logged frames, then the "
    "forkserver started in its place 0.1 to 1 s after it appeared",
}


def passed_by_mode(records: list[dict[str, Any]]) -> list[str]:
    """The table of runs and passes per mode."""
    lines = ["| mode | runs | passed |", "| --- | --- | --- |"]
    for mode in MODES:
        runs = [r for r in records if r["mode"] == mode]
        if runs:
            lines.append(
                f"| {mode} | {len(runs)} | {sum(r['passed'] for r in runs)} / {len(runs)} |"
            )
    return lines


def markdown(result: dict[str, Any]) -> str:
    what = KILLS[result["fault"]].format(every=result["kill_every_s"], kills=result["kills"])
    lines = heading(
        result,
        f"A3C under kills ({result['fault']}), then SIGINT",
        f"Each run: {what}; SIGINT once an evaluation reached {GOAL:.0f} and the kills were done.",
    )
    lines += [
        *passed_by_mode(result["records"]),
        "",
        "| mode | seed | kills | killed | restarts | frames | best eval | goal at s "
        "| stopped in s | exit | passed | why not |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["records"]:
        best = "-" if r["best_eval_return"] is None else f"{r['best_eval_return']:.1f}"
        killed = ", ".join(_role(kill) for kill in r["kill_log"])
        lines.append(
            f"| {r['mode']} | {r['seed']} | {r['kills']} | {killed} | {r['worker_restarts']} | "
            f"{r['frames']:,} | {best} | {r['time_to_goal_s']} | {r['stop_s']} | "
            f"{r['returncode']} | {'yes' if r['passed'] else 'no'} | {'; '.join(r['failures'])} |"
        )
    return "\n".join(lines) + "\n"


def role_of(pid: int, learner: int) -> str:
    """What process ``pid`` of the run of ``learner`` is: the forkserver, a worker (its
    children, which carry its command line, or a spawned one), the resource tracker, or other."""
    if pid == processes.forkserver_pid(learner):
        return "forkserver"
    if pid in processes.worker_pids(learner):
        return "worker"
    return "resource tracker" if "resource_tracker" in command_line(pid) else "other"


def _role(kill: dict[str, Any]) -> str:
    """A kill's victim as recorded (runs before roles were recorded: a guess from the command
    line, where the forkserver and the workers it forked look alike)."""
    if "role" in kill:
        return str(kill["role"])
    command = kill.get("what", "")
    if "resource_tracker" in command:
        return "resource tracker"
    return "forkserver or its worker" if "forkserver" in command else "worker"


def exception_markdown(result: dict[str, Any]) -> str:
    lines = heading(
        result,
        "A3C's loop raises an unexpected error, then the run is resumed",
        "Each run's `Trainer.step` raises a `RuntimeError` at a random frame count (20k-120k); "
        "the run must exit nonzero with the error in one line of stderr, leave `checkpoint.pt`, "
        "`summary.json` with the error and `traceback.txt`; then `--resume RUN_DIR` until an "
        f"evaluation reached {GOAL:.0f}, and SIGINT.",
    )
    lines += [
        *passed_by_mode(result["records"]),
        "",
        "| mode | seed | raised at frames | exit | stderr's last line | checkpoint frames "
        "| resumed best eval | stopped in s | passed | why not |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["records"]:
        best = r.get("resumed_best_eval_return")
        last = (r["stderr"] or [""])[-1].replace("|", "\\|")
        lines.append(
            f"| {r['mode']} | {r['seed']} | {r['raised_at_frames']} | {r['returncode']} | "
            f"`{last[:90]}` | {r.get('checkpoint_frames')} | "
            f"{'-' if best is None else f'{best:.1f}'} | {r.get('resumed_stop_s')} | "
            f"{'yes' if r['passed'] else 'no'} | {'; '.join(r['failures'])} |"
        )
    return "\n".join(lines) + "\n"


FAULTS = ("workers", "random", "forkserver", "exception", "learner")
DEFAULT_KILLS = {"workers": 6, "random": 5, "forkserver": 2}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    given = list(argv)
    argv, extra = split_recipe_options(argv)
    parser = make_parser("faults", __doc__)
    parser.add_argument(
        "--fault",
        choices=FAULTS,
        default="workers",
        help="workers (default), random, forkserver: SIGKILL processes of the run (see Killer), "
        "then SIGINT; exception: raise an error in the loop, then resume; learner: SIGKILL the "
        "learner, then resume",
    )
    parser.add_argument(
        "--mode",
        choices=(*MODES, "both"),
        default="both",
        help="hogwild: recipes/a3c.py; collector: recipes/ga3c.py",
    )
    parser.add_argument("--runs", type=int, default=10, help="runs per mode (default 10)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--kill-every", type=float, default=5.0, help="seconds between kills")
    parser.add_argument(
        "--kills", type=int, default=None, help="kills before the SIGINT (6 workers, 5 random)"
    )
    parser.add_argument(
        "--stop-within", type=float, default=10.0, help="seconds a run may take to stop"
    )
    parser.add_argument(
        "--timeout", type=float, default=900.0, help="seconds before a run is killed as hung"
    )
    parser.add_argument("--out-dir", type=Path, default=RESULTS, help="where results go")
    parser.add_argument("--runs-dir", type=Path, default=None, help="keep the run directories here")
    args = parser.parse_args(argv)
    if args.kills is None:
        args.kills = DEFAULT_KILLS.get(args.fault, 0)
    if args.fault == "forkserver" and args.kills != 2:
        parser.error(f"--fault forkserver kills twice, got --kills {args.kills}")
    for name in ("runs",) + (("kills",) if args.fault in DEFAULT_KILLS else ()):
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
        "fault": args.fault,
        "kill_every_s": args.kill_every,
        "kills": args.kills,
        "stop_within_s": args.stop_within,
        "records": records,
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)

    name = "faults" if args.fault == "workers" else f"faults-{args.fault}"
    pages = {"learner": learner_markdown, "exception": exception_markdown}

    def write() -> str:
        text = pages.get(args.fault, markdown)(result)
        (args.out_dir / f"{name}.md").write_text(text)
        (args.out_dir / f"{name}.json").write_text(json.dumps(result, indent=2))
        return text

    signal.signal(signal.SIGTERM, raise_interrupt)
    rng = random.Random(0)
    run = {"learner": learner_fault_run, "exception": exception_run}.get(args.fault, fault_run)
    with runs_folder(args.runs_dir, "rlpipe-faults-") as scratch:
        for seed in range(args.first_seed, args.first_seed + args.runs):
            for mode in modes:
                run_dir = scratch / f"{args.fault}-{mode}-seed{seed}"
                record = run(mode, seed, run_dir, extra, args, rng)
                if args.fault == "learner":
                    what = f"learner killed at {record['killed_at_frames']} frames"
                elif args.fault == "exception":
                    what = f"raised at {record['raised_at_frames']} frames"
                else:
                    what = f"{record['kills']} kills"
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
