"""Cart-pole env steps per second: raw MuJoCo, dm-control, TorchRL's DMControlEnv and rlpipe's
batched MuJoCo backend, side by side, each measurement in a fresh process (see ``measure``).

For each number of environments N and MuJoCo/torch thread count it measures:
- ``mj_step loop``: a Python loop of ``mujoco.mj_step`` over N ``MjData`` with random actions
  in [-1, 1] (the physics alone);
- ``dm_control env.step``: a Python loop over N ``dm_control.suite`` environments;
- ``DMControlEnv rollout``: TorchRL's ``DMControlEnv`` in a ``SerialEnv(N)``, ``env.rollout``;
- ``DMControlEnv Collector``: the same env in a TorchRL ``Collector`` with an MLP policy;
- ``mujoco backend rollout`` / ``mujoco backend Collector``: ``envs.make_env("cartpole-balance")``
  (``MujocoCartpoleEnv`` and make_env's transforms), the same two ways.

Every rollout and Collector runs a small MLP policy (5 -> 64 -> 64 -> 1, tanh). The Python loops
apply a constant action. Writes ``results/throughput.md`` and ``results/throughput.json``.

    python benchmarks/throughput.py
    python benchmarks/throughput.py --sizes 1 16 --min-time 0.5
"""

from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch
import tyro
from dm_control import suite
from dm_control.suite import cartpole
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import CatTensors, DMControlEnv, DoubleToFloat, SerialEnv, TransformedEnv

import envs

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass
class Options:
    sizes: list[int] = field(default_factory=lambda: [1, 16, 256, 1024])
    """Numbers of environments N to measure."""
    threads: list[int] = field(default_factory=lambda: [1, 2])
    """MuJoCo thread counts for the mujoco backend; the other methods use 1. Torch always uses
    one thread: a second one competes with MuJoCo's (measured: 92k against 116k steps/s)."""
    min_time: float = 2.0
    """Seconds each measurement runs at least (after one warm-up call)."""
    dm_control_max_envs: int = 1024
    """Skip the dm-control and DMControlEnv methods above this N (they take seconds per step)."""
    out_dir: Path = RESULTS
    """Where throughput.md and throughput.json are written."""
    only: tuple[str, str, str] | None = None
    """Internal: measure one METHOD N THREADS in this process and print its rate as JSON."""


def _policy() -> TensorDictModule:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))
    return TensorDictModule(nn.Sequential(net, nn.Tanh()), ["observation"], ["action"])


def _rate(call: Callable[[], int], min_time: float) -> float:
    """Env steps per second of ``call`` (which returns how many env steps it made)."""
    call()
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_time or steps == 0:
        steps += call()
    return steps / elapsed


def _mj_step_loop(n: int) -> Callable[[], int]:
    xml, assets = cartpole.get_model_and_assets()
    model = mujoco.MjModel.from_xml_string(xml, assets)
    datas = [mujoco.MjData(model) for _ in range(n)]
    calls = max(1, 2048 // n)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(calls, n))

    def run() -> int:
        for t in range(calls):
            for data, action in zip(datas, actions[t], strict=True):
                data.ctrl[0] = action
                mujoco.mj_step(model, data)
        return calls * n

    return run


def _dm_control_loop(n: int) -> Callable[[], int]:
    suite_envs = [suite.load("cartpole", "balance", task_kwargs={"random": i}) for i in range(n)]
    for env in suite_envs:
        env.reset()
    action = np.array([0.1])
    calls = max(1, 256 // n)

    def run() -> int:
        for _ in range(calls):
            for env in suite_envs:
                if env.step(action).last():
                    env.reset()
        return calls * n

    return run


def _dmcontrol_env(n: int) -> TransformedEnv:
    base = SerialEnv(n, functools.partial(DMControlEnv, "cartpole", "balance"))
    env = TransformedEnv(base, CatTensors(["position", "velocity"], "observation", del_keys=False))
    env.append_transform(DoubleToFloat(in_keys=["observation", "reward"], in_keys_inv=["action"]))
    return env


def _rollout(env: TransformedEnv, steps: int) -> Callable[[], int]:
    policy = _policy()
    n = env.batch_size[0]

    def run() -> int:
        with torch.no_grad():
            env.rollout(steps, policy, break_when_any_done=False)
        return steps * n

    return run


def _collector(env: TransformedEnv, steps: int) -> Callable[[], int]:
    n = env.batch_size[0]
    collector = Collector(env, _policy(), frames_per_batch=n * steps, total_frames=-1)
    batches = iter(collector)

    def run() -> int:
        return next(batches).numel()

    return run


def _mujoco_env(n: int, threads: int) -> TransformedEnv:
    return envs.make_env("cartpole-balance", num_envs=n, threads=threads, seed=0)


def _slow(n: int) -> int:
    return max(2, 256 // n)


def _fast(n: int) -> int:
    return max(4, 4096 // n)


METHODS: dict[str, Callable[[int, int], Callable[[], int]]] = {
    "mj_step loop": lambda n, _: _mj_step_loop(n),
    "dm_control env.step": lambda n, _: _dm_control_loop(n),
    "DMControlEnv rollout": lambda n, _: _rollout(_dmcontrol_env(n), _slow(n)),
    "DMControlEnv Collector": lambda n, _: _collector(_dmcontrol_env(n), _slow(n)),
    "mujoco backend rollout": lambda n, t: _rollout(_mujoco_env(n, t), _fast(n)),
    "mujoco backend Collector": lambda n, t: _collector(_mujoco_env(n, t), _fast(n)),
}
SINGLE_THREAD = {
    "mj_step loop",
    "dm_control env.step",
    "DMControlEnv rollout",
    "DMControlEnv Collector",
}


def measure(method: str, n: int, threads: int, min_time: float) -> float:
    """Steps per second of one method, measured in a fresh process.

    Measured in one process, the mujoco backend's 2-thread rates after the DMControlEnv runs
    were about 30% below those of a fresh process (104k against 143k steps/s at N = 256), so
    every measurement gets its own interpreter.
    """
    command = [
        sys.executable,
        __file__,
        "--only",
        method,
        str(n),
        str(threads),
        "--min-time",
        str(min_time),
    ]
    out = subprocess.run(command, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{method} N={n} threads={threads} failed:\n{out.stderr}")
    return float(json.loads(out.stdout.strip().splitlines()[-1])["steps_per_s"])


def main(cfg: Options) -> list[dict[str, Any]]:
    for name, values in (("sizes", cfg.sizes), ("threads", cfg.threads)):
        if not values or any(v < 1 for v in values):
            raise SystemExit(f"error: --{name} must be integers >= 1, got {values}")
    if cfg.min_time <= 0:
        raise SystemExit(f"error: --min-time must be > 0, got {cfg.min_time}")
    if cfg.only is not None:
        method, n, threads = cfg.only[0], int(cfg.only[1]), int(cfg.only[2])
        if method not in METHODS:
            raise SystemExit(f"error: --only method must be one of {list(METHODS)}, got {method!r}")
        torch.set_num_threads(1)
        print(json.dumps({"steps_per_s": _rate(METHODS[method](n, threads), cfg.min_time)}))
        return []
    records: list[dict[str, Any]] = []
    for n in cfg.sizes:
        for method in METHODS:
            if method.startswith(("dm_control", "DMControlEnv")) and n > cfg.dm_control_max_envs:
                continue
            for threads in [1] if method in SINGLE_THREAD else cfg.threads:
                rate = measure(method, n, threads, cfg.min_time)
                records.append(
                    {"method": method, "num_envs": n, "threads": threads, "steps_per_s": rate}
                )
                print(
                    f"{method:<26} N={n:<5} threads={threads}: {rate:>12,.0f} steps/s", flush=True
                )
    write(records, cfg)
    return records


def _row(label: str, cells: list[str]) -> str:
    return f"| {label} | " + " | ".join(cells) + " |"


def _table(records: list[dict[str, Any]], sizes: list[int]) -> str:
    rates = {(r["method"], r["num_envs"], r["threads"]): r["steps_per_s"] for r in records}
    columns = [f"N={n}" for n in sizes]
    rule = ["---"] * (len(sizes) + 1)
    lines = [_row("method | threads", columns), _row("---", rule)]
    rows = sorted(
        {(str(r["method"]), int(r["threads"])) for r in records},
        key=lambda key: (key[1], _ORDER.index(key[0])),
    )
    for method, threads in rows:
        cells = [
            f"{rates[(method, n, threads)]:,.0f}" if (method, n, threads) in rates else "-"
            for n in sizes
        ]
        lines.append(_row(f"{method} | {threads}", cells))
    lines += ["", _row("ratio | threads", columns), _row("---", rule)]
    for numerator, denominator in _RATIOS:
        for threads in sorted({threads for _, threads in rows}):
            cells = []
            for n in sizes:
                top, bottom = rates.get((numerator, n, threads)), rates.get((denominator, n, 1))
                cells.append(f"{top / bottom:.1f}x" if top and bottom else "-")
            if any(c != "-" for c in cells):
                lines.append(_row(f"{numerator} / {denominator} | {threads}", cells))
    return "\n".join(lines)


_ORDER = list(METHODS)
_RATIOS = [
    ("mujoco backend Collector", "DMControlEnv Collector"),
    ("mujoco backend Collector", "mj_step loop"),
    ("mujoco backend rollout", "DMControlEnv rollout"),
]


def write(records: list[dict[str, Any]], cfg: Options) -> None:
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    meta = {
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpus": len(os.sched_getaffinity(0)),
        "options": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
    }
    (cfg.out_dir / "throughput.json").write_text(
        json.dumps({"meta": meta, "results": records}, indent=2)
    )
    table = _table(records, cfg.sizes)
    header = (
        "# Cart-pole throughput (env steps per second)\n\n"
        f"`python benchmarks/throughput.py`; {meta['cpus']} CPUs, torch {meta['torch']}, "
        f"mujoco {meta['mujoco']}. Ratios divide by the single-thread baseline at the same N.\n\n"
    )
    (cfg.out_dir / "throughput.md").write_text(header + table + "\n")
    print()
    print(table)


if __name__ == "__main__":
    main(tyro.cli(Options, description=__doc__))
