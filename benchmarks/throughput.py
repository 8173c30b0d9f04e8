"""Cart-pole env steps per second: raw MuJoCo, dm-control, TorchRL's DMControlEnv and rlpipe's
batched MuJoCo backend, side by side, each measurement in a fresh process (see ``measure``).

For each number of environments N and MuJoCo/torch thread count it measures:
- ``physics limit (mujoco.rollout)``: ``mujoco.rollout.rollout`` of N copies of dm-control's
  cart-pole model for 256 steps a call from random states and controls, one thread: the
  physics with no Python per step, what every other row is divided by;
- ``mj_step loop``: a Python loop of ``mujoco.mj_step`` over N ``MjData`` with random actions
  in [-1, 1];
- ``dm_control env.step``: a Python loop over N ``dm_control.suite`` environments;
- ``DMControlEnv rollout``: TorchRL's ``DMControlEnv`` in a ``SerialEnv(N)``, ``env.rollout``;
- ``DMControlEnv Collector``: the same env in a TorchRL ``Collector`` with an MLP policy;
- ``mujoco backend rollout`` / ``mujoco backend Collector``: ``envs.make_env("cartpole-balance")``
  (``MujocoCartpoleEnv`` and make_env's transforms), the same two ways;
- ``mujoco backend RolloutCollector``: the same env and policy in
  ``rlpipe.collectors.RolloutCollector`` (the Collector's batches, stepped on plain tensors);
- ``A3C worker Collector``: what one of ``recipes/a3c.py``'s workers runs: the env with 3
  discrete actions and action repeat 2 (each step is 2 control steps), the categorical policy's
  ``fast_policy`` (``CategoricalSampler``), batches of 8 steps, every device named ``cpu`` as
  ``rlpipe.collectors.async_collector`` names them (``..., devices unnamed``: TorchRL's defaults);
- ``gymnasium make_vec``: ``gymnasium.make_vec("rlpipe/cartpole-balance-v0", num_envs=N,
  vectorization_mode="vector_entry_point")`` (``envs.CartpoleVectorEnv``), stepped with a
  constant action, as a gymnasium user's loop would;
- ``A3C worker RolloutCollector``: what a hogwild worker runs since the fast loop
  (``rlpipe.collectors.local_collector``): the same env, policy and batches, on plain tensors.

Every rollout and Collector of the first five runs a small MLP policy (5 -> 64 -> 64 -> 1, tanh).
The Python loops apply a constant action. ``--baseline REV`` also measures the rlpipe methods
with the code of revision ``REV`` (a git worktree on ``PYTHONPATH``), each right after the
current code's, for a ratio from one run. A second table splits one step of the A3C worker's
Collector (N = 16) into its layers. Writes ``results/throughput.md`` and ``throughput.json``.

    python benchmarks/throughput.py
    python benchmarks/throughput.py --baseline f72988a
    python benchmarks/throughput.py --sizes 1 16 --min-time 0.5
"""

from __future__ import annotations

import functools
import json
import os
import platform
import shlex
import signal
import statistics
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
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import CatTensors, DMControlEnv, DoubleToFloat, SerialEnv, TransformedEnv

import envs

# Appended, not prepended: a --baseline measurement puts the old tree first on PYTHONPATH, and
# its envs and rlpipe must win over this checkout's. benchmarks._runs is imported where the
# parent process uses it: in a measuring child, "benchmarks" is the old tree's.
sys.path.append(str(Path(__file__).resolve().parents[1]))

# dm-control is imported where it is used, after torch's compiler stack (tensordict, torchrl):
# a child process inherits MUJOCO_GL=egl from envs.choose_backend, and importing triton after
# dm-control has loaded EGL crashes the interpreter (segmentation fault, nothing on stderr).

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
    repeats: int = 1
    """Measure each method this many times, each in a fresh process, the current code and
    ``--baseline`` in turn, and report the median (this machine's rates vary by +-30% between
    single measurements)."""
    dm_control_max_envs: int = 1024
    """Skip the dm-control and DMControlEnv methods above this N (they take seconds per step)."""
    methods: list[str] | None = None
    """Measure only these methods (default: all of them; see above)."""
    baseline: str | None = None
    """A git revision whose envs/ and rlpipe/ are measured too, for the rlpipe methods."""
    layer_envs: int = 16
    """N for the table of the A3C worker step's layers (0: skip it)."""
    out_dir: Path = RESULTS
    """Where throughput.md and throughput.json are written."""
    only: tuple[str, str, str] | None = None
    """Internal: measure one METHOD N THREADS in this process and print its rate as JSON."""
    layers_only: bool = False
    """Internal: time the layers of the A3C worker step in this process, print them as JSON."""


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


PHYSICS_STEPS = 256
"""Steps per ``mujoco.rollout`` call of the physics limit."""


def _physics_limit(n: int) -> Callable[[], int]:
    from dm_control.suite import cartpole
    from mujoco import rollout

    xml, assets = cartpole.get_model_and_assets()
    model = mujoco.MjModel.from_xml_string(xml, assets)
    data = mujoco.MjData(model)
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    rng = np.random.default_rng(0)
    state = np.zeros((n, size))
    initial = mujoco.MjData(model)
    for i in range(n):
        initial.qpos[:] = rng.uniform(-0.1, 0.1, model.nq)
        state_row = np.empty(size)
        mujoco.mj_getState(model, initial, state_row, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        state[i] = state_row
    control = rng.uniform(-1, 1, size=(n, PHYSICS_STEPS, model.nu))
    models = [model] * n

    def run() -> int:
        rollout.rollout(models, data, state, control, nstep=PHYSICS_STEPS)
        return PHYSICS_STEPS * n

    return run


def _mj_step_loop(n: int) -> Callable[[], int]:
    from dm_control.suite import cartpole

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
    from dm_control import suite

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


def _gymnasium_vector(n: int, threads: int) -> Callable[[], int]:
    import gymnasium

    vector = gymnasium.make_vec(
        envs.GYM_IDS["balance"],
        num_envs=n,
        vectorization_mode="vector_entry_point",
        threads=threads,
    )
    vector.reset(seed=0)
    action = np.full((n, 1), 0.1, dtype=np.float32)
    calls = max(4, 4096 // n)

    def run() -> int:
        for _ in range(calls):
            vector.step(action)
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
    collector = Collector(
        env,
        _policy(),
        frames_per_batch=n * steps,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)

    def run() -> int:
        return next(batches).numel()

    return run


def _rollout_collector(env: TransformedEnv, steps: int, policy: Any) -> Callable[[], int]:
    from rlpipe.collectors import RolloutCollector

    n = env.batch_size[0]
    batches = iter(RolloutCollector(env, policy, frames_per_batch=n * steps))

    def run() -> int:
        return next(batches).numel()

    return run


def _mujoco_env(n: int, threads: int) -> TransformedEnv:
    return envs.make_env("cartpole-balance", num_envs=n, threads=threads, seed=0)


A3C_WORKER_STEPS = 8
"""``recipes/a3c.py``'s ``--t-max``: steps per worker batch."""
A3C_CONTROL_STEPS = 2
"""``recipes/a3c.py``'s action repeat on the cart-pole: control steps per worker step."""
CPU = {"env_device": "cpu", "policy_device": "cpu", "storing_device": "cpu"}
"""``rlpipe.collectors.ON_CPU``, written here because ``--baseline`` runs this script with older
revisions of rlpipe, which do not have it."""


def _a3c_worker_env(n: int, threads: int) -> TransformedEnv:
    return envs.make_env(
        "cartpole-balance",
        num_envs=n,
        threads=threads,
        seed=0,
        discrete_actions=3,
        action_repeat=A3C_CONTROL_STEPS,
    )


def _a3c_worker_policy(env: TransformedEnv) -> Any:
    from rlpipe.models import fast_policy, make_policy

    torch.manual_seed(0)
    return fast_policy(make_policy(env))


def _a3c_worker(n: int, threads: int, devices: dict[str, str]) -> Callable[[], int]:
    env = _a3c_worker_env(n, threads)
    collector = Collector(
        env,
        _a3c_worker_policy(env),
        frames_per_batch=n * A3C_WORKER_STEPS,
        total_frames=-1,
        auto_register_policy_transforms=False,
        **devices,
    )
    batches = iter(collector)

    def run() -> int:
        return next(batches).numel()

    return run


def _microseconds(call: Callable[[], object], min_time: float) -> float:
    call()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_time or calls == 0:
        call()
        calls += 1
    return elapsed / calls * 1e6


def layers(n: int, min_time: float) -> dict[str, float]:
    """Microseconds of each layer of one A3C worker step of ``n`` envs, cumulative from the
    physics out (each env entry includes the ones before it); the policy's call, and the
    Collector's whole step per env step."""
    env = _a3c_worker_env(n, 1)
    policy = _a3c_worker_policy(env)
    base = env.base_env
    state = env.reset()
    policy(state)
    repeat = base.action_repeat

    def physics() -> None:
        for _ in range(repeat):
            base._batch.step()

    collector = Collector(
        env,
        policy,
        frames_per_batch=n * A3C_WORKER_STEPS,
        total_frames=-1,
        auto_register_policy_transforms=False,
        **CPU,
    )
    batches = iter(collector)
    timings: dict[str, float] = {}
    step_tensors = getattr(base, "step_tensors", None)
    if step_tensors is not None:
        from rlpipe.collectors import RolloutCollector

        action = state["action"]
        fast_batches = iter(RolloutCollector(env, policy, frames_per_batch=n * A3C_WORKER_STEPS))
        timings.update(
            {
                "step_tensors (physics, rewards, observations; no TensorDict)": _microseconds(
                    lambda: step_tensors(action), min_time
                ),
                "RolloutCollector, per step": _microseconds(lambda: next(fast_batches), min_time)
                / A3C_WORKER_STEPS,
            }
        )
    timings = {
        "MuJoCo physics (mujoco.batch steps)": _microseconds(physics, min_time),
        "+ rewards, observations, flags (MujocoCartpoleEnv._step)": _microseconds(
            lambda: base._step(state), min_time
        ),
        "+ TorchRL EnvBase.step": _microseconds(lambda: base.step(state.clone(False)), min_time),
        "+ TransformedEnv around it": _microseconds(lambda: env.step(state.clone(False)), min_time),
        "+ step_and_maybe_reset": _microseconds(
            lambda: env.step_and_maybe_reset(state.clone(False)), min_time
        ),
        "policy (CategoricalSampler)": _microseconds(lambda: policy(state), min_time),
        "Collector, per step": _microseconds(lambda: next(batches), min_time) / A3C_WORKER_STEPS,
        **timings,
    }
    collector.shutdown()
    return timings


def _slow(n: int) -> int:
    return max(2, 256 // n)


def _fast(n: int) -> int:
    return max(4, 4096 // n)


def _a3c_worker_rollout_collector(n: int, threads: int) -> Callable[[], int]:
    env = _a3c_worker_env(n, threads)
    return _rollout_collector(env, A3C_WORKER_STEPS, _a3c_worker_policy(env))


METHODS: dict[str, Callable[[int, int], Callable[[], int]]] = {
    "physics limit (mujoco.rollout)": lambda n, _: _physics_limit(n),
    "mj_step loop": lambda n, _: _mj_step_loop(n),
    "dm_control env.step": lambda n, _: _dm_control_loop(n),
    "DMControlEnv rollout": lambda n, _: _rollout(_dmcontrol_env(n), _slow(n)),
    "DMControlEnv Collector": lambda n, _: _collector(_dmcontrol_env(n), _slow(n)),
    "mujoco backend rollout": lambda n, t: _rollout(_mujoco_env(n, t), _fast(n)),
    "mujoco backend Collector": lambda n, t: _collector(_mujoco_env(n, t), _fast(n)),
    "mujoco backend RolloutCollector": lambda n, t: _rollout_collector(
        _mujoco_env(n, t), _fast(n), _policy()
    ),
    "A3C worker Collector": lambda n, t: _a3c_worker(n, t, CPU),
    "A3C worker Collector, devices unnamed": lambda n, t: _a3c_worker(n, t, {}),
    "A3C worker RolloutCollector": _a3c_worker_rollout_collector,
    "gymnasium make_vec": _gymnasium_vector,
}
RLPIPE_METHODS = (
    "mujoco backend rollout",
    "mujoco backend Collector",
    "mujoco backend RolloutCollector",
    "A3C worker Collector",
    "A3C worker RolloutCollector",
    "gymnasium make_vec",
)
"""The methods whose speed comes from envs/ and rlpipe/, measured at ``--baseline`` too (a
revision before a939cfe has no RolloutCollector: pick a later one)."""
SINGLE_THREAD = {
    "physics limit (mujoco.rollout)",
    "mj_step loop",
    "dm_control env.step",
    "DMControlEnv rollout",
    "DMControlEnv Collector",
}


def _fresh(arguments: list[str], code: Path | None) -> Any:
    """Run this script with ``arguments`` in a fresh interpreter, ``envs`` and ``rlpipe``
    imported from ``code`` if given; its last line of output, parsed as JSON."""
    from benchmarks._runs import with_code

    environment = with_code(os.environ, code)
    command = [sys.executable, __file__, *arguments]
    out = subprocess.run(command, capture_output=True, text=True, check=False, env=environment)
    if out.returncode != 0:
        raise RuntimeError(
            f"{' '.join(arguments)} failed with exit code {out.returncode}:\n{out.stderr}"
        )
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(method: str, n: int, threads: int, min_time: float, code: Path | None = None) -> float:
    """Steps per second of one method, measured in a fresh process (with the rlpipe code of
    the ``code`` tree if given).

    Measured in one process, the mujoco backend's 2-thread rates after the DMControlEnv runs
    were about 30% below those of a fresh process (104k against 143k steps/s at N = 256), so
    every measurement gets its own interpreter.
    """
    arguments = ["--only", method, str(n), str(threads), "--min-time", str(min_time)]
    return float(_fresh(arguments, code)["steps_per_s"])


def main(cfg: Options) -> list[dict[str, Any]]:
    for name, values in (("sizes", cfg.sizes), ("threads", cfg.threads)):
        if not values or any(v < 1 for v in values):
            raise SystemExit(f"error: --{name} must be integers >= 1, got {values}")
    if cfg.min_time <= 0:
        raise SystemExit(f"error: --min-time must be > 0, got {cfg.min_time}")
    if cfg.repeats < 1:
        raise SystemExit(f"error: --repeats must be >= 1, got {cfg.repeats}")
    if cfg.layer_envs < 0:
        raise SystemExit(
            f"error: --layer-envs must be >= 0 (0: no layer table), got {cfg.layer_envs}"
        )
    if cfg.only is not None:
        method, n, threads = cfg.only[0], int(cfg.only[1]), int(cfg.only[2])
        if method not in METHODS:
            raise SystemExit(f"error: --only method must be one of {list(METHODS)}, got {method!r}")
        torch.set_num_threads(1)
        print(json.dumps({"steps_per_s": _rate(METHODS[method](n, threads), cfg.min_time)}))
        return []
    if cfg.layers_only:
        torch.set_num_threads(1)
        print(json.dumps(layers(cfg.layer_envs, cfg.min_time)))
        return []
    # Here, not at the top: a measuring child runs with a baseline tree first on its path,
    # whose benchmarks package may predate baseline_tree.
    from benchmarks._runs import baseline_tree

    unknown = [method for method in cfg.methods or [] if method not in METHODS]
    if unknown:
        raise SystemExit(f"error: unknown --methods {unknown}; known: {list(METHODS)}")
    records: list[dict[str, Any]] = []
    step_layers: dict[str, Any] = {}
    with baseline_tree(cfg.baseline) as tree:
        for n in cfg.sizes:
            for method in cfg.methods or METHODS:
                if (
                    method.startswith(("dm_control", "DMControlEnv"))
                    and n > cfg.dm_control_max_envs
                ):
                    continue
                for threads in [1] if method in SINGLE_THREAD else cfg.threads:
                    codes: list[tuple[str, Path | None]] = [(method, None)]
                    if tree is not None and method in RLPIPE_METHODS:
                        codes.append((f"{method} @ {cfg.baseline}", tree))
                    rates: dict[str, list[float]] = {label: [] for label, _ in codes}
                    for _ in range(cfg.repeats):
                        for label, code in codes:
                            rates[label].append(measure(method, n, threads, cfg.min_time, code))
                    for label, measured in rates.items():
                        rate = statistics.median(measured)
                        records.append(
                            {
                                "method": label,
                                "num_envs": n,
                                "threads": threads,
                                "steps_per_s": rate,
                                "repeats_steps_per_s": measured,
                            }
                        )
                        spread = f" [{min(measured):,.0f}, {max(measured):,.0f}]"
                        print(
                            f"{label:<40} N={n:<5} threads={threads}: {rate:>12,.0f} steps/s"
                            + (spread if len(measured) > 1 else ""),
                            flush=True,
                        )
        if cfg.layer_envs:
            arguments = ["--layers-only", "--layer-envs", str(cfg.layer_envs)]
            arguments += ["--min-time", str(cfg.min_time)]
            versions: list[tuple[str, Path | None]] = [("current", None)]
            if tree is not None:
                versions.append((str(cfg.baseline), tree))
            timings: dict[str, list[dict[str, float]]] = {version: [] for version, _ in versions}
            for _ in range(cfg.repeats):
                for version, code in versions:
                    timings[version].append(_fresh(arguments, code))
            for version, runs in timings.items():
                step_layers[version] = {
                    layer: statistics.median(run[layer] for run in runs) for layer in runs[0]
                }
    write(records, step_layers, cfg)
    return records


def _row(label: str, cells: list[str]) -> str:
    return f"| {label} | " + " | ".join(cells) + " |"


def _layer_table(step_layers: dict[str, dict[str, float]], n: int) -> str:
    versions = list(step_layers)
    lines = [
        f"Where one step of the A3C worker's Collector goes, N = {n} (2 control steps each), in "
        "us: each env row includes the env rows above it; the Collector's step includes the "
        "whole env step and the policy.",
        "",
        _row("layer", [f"{version} us" for version in versions]),
        _row("---", ["---"] * len(versions)),
    ]
    for layer in step_layers[versions[0]]:
        cells = [f"{step_layers[version].get(layer, float('nan')):.0f}" for version in versions]
        lines.append(_row(layer, cells))
    return "\n".join(lines)


def _table(records: list[dict[str, Any]], sizes: list[int]) -> str:
    rates = {(r["method"], r["num_envs"], r["threads"]): r["steps_per_s"] for r in records}
    columns = [f"N={n}" for n in sizes]
    rule = ["---"] * (len(sizes) + 1)
    lines = [_row("method | threads", columns), _row("---", rule)]
    rows = sorted(
        {(str(r["method"]), int(r["threads"])) for r in records},
        key=lambda key: (key[1], _ORDER.index(key[0].split(" @ ")[0]), key[0]),
    )
    for method, threads in rows:
        cells = [
            f"{rates[(method, n, threads)]:,.0f}" if (method, n, threads) in rates else "-"
            for n in sizes
        ]
        lines.append(_row(f"{method} | {threads}", cells))
    lines += ["", _row("ratio | threads", columns), _row("---", rule)]
    for numerator, denominator, per_step in _RATIOS:
        for threads in sorted({threads for _, threads in rows}):
            cells = []
            for n in sizes:
                top, bottom = rates.get((numerator, n, threads)), rates.get((denominator, n, 1))
                cells.append(f"{per_step * top / bottom:.2f}x" if top and bottom else "-")
            if any(c != "-" for c in cells):
                steps = f", control steps ({per_step} a step)" if per_step != 1 else ""
                lines.append(_row(f"{numerator}{steps} / {denominator} | {threads}", cells))
    for method, threads in rows:
        if " @ " not in method:
            continue
        current = method.split(" @ ")[0]
        cells = []
        for n in sizes:
            top, bottom = rates.get((current, n, threads)), rates.get((method, n, threads))
            cells.append(f"{top / bottom:.2f}x" if top and bottom else "-")
        lines.append(_row(f"{current} / {method} | {threads}", cells))
    return "\n".join(lines)


_ORDER = list(METHODS)
PHYSICS = "physics limit (mujoco.rollout)"
_RATIOS: list[tuple[str, str, int]] = [
    ("mujoco backend Collector", PHYSICS, 1),
    ("mujoco backend RolloutCollector", PHYSICS, 1),
    ("mujoco backend RolloutCollector", "mujoco backend Collector", 1),
    ("A3C worker RolloutCollector", "A3C worker Collector", 1),
    ("A3C worker RolloutCollector", PHYSICS, A3C_CONTROL_STEPS),
    ("gymnasium make_vec", PHYSICS, 1),
    ("gymnasium make_vec", "dm_control env.step", 1),
    ("mujoco backend Collector", "DMControlEnv Collector", 1),
    ("mujoco backend Collector", "mj_step loop", 1),
    ("mujoco backend rollout", "DMControlEnv rollout", 1),
]
"""Rows of the ratio table: numerator, denominator (its 1-thread rate), and the control steps in
one of the numerator's steps (the A3C worker's env repeats each action twice)."""


def write(
    records: list[dict[str, Any]], step_layers: dict[str, dict[str, float]], cfg: Options
) -> None:
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    meta = {
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpus": len(os.sched_getaffinity(0)),
        "options": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
    }
    (cfg.out_dir / "throughput.json").write_text(
        json.dumps({"meta": meta, "results": records, "layers": step_layers}, indent=2)
    )
    table = _table(records, cfg.sizes)
    if step_layers:
        table += "\n\n" + _layer_table(step_layers, cfg.layer_envs)
    command = "".join(f" {shlex.quote(argument)}" for argument in sys.argv[1:])
    header = (
        "# Cart-pole throughput (env steps per second)\n\n"
        f"`python benchmarks/throughput.py{command}`; {meta['cpus']} CPUs, torch {meta['torch']}, "
        f"mujoco {meta['mujoco']}. Ratios divide by the single-thread baseline at the same N; "
        "`X / X @ REV` divides the current code's rate by revision REV's, measured right after "
        "it. Steps are env steps of the batch times N.\n\n"
    )
    (cfg.out_dir / "throughput.md").write_text(header + table + "\n")
    print()
    print(table)


if __name__ == "__main__":
    # SIGTERM (``timeout``, a job scheduler) as an exit, so that the baseline worktree is removed
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    main(tyro.cli(Options, description=__doc__))
