"""Each piece rlpipe writes itself (docs/reimplemented.md) against the TorchRL or torch piece it
replaces, on the installed versions, in one process, their blocks taking turns:

- the A3C worker's batch (16 cart-poles, action repeat 2, 8 steps): ``RolloutCollector``
  against TorchRL's ``Collector``, both with the same policy;
- an evaluation (5 episodes): ``evaluate``'s tensor path against TorchRL's ``env.rollout``;
- a policy step on 16 observations: ``CategoricalSampler.act`` against the actor module on a
  TensorDict;
- the actor's network on 16 rows: ``PlainMLP`` against TorchRL's ``MLP``;
- clipping A3C's gradients: ``rlpipe.optim.clip_grad_norm`` against
  ``torch.nn.utils.clip_grad_norm_``;
- epsilon annealing over a tabular batch of 64 frames: ``rlpipe.exploration.anneal`` against
  ``EGreedyModule.step``.

Each row gives the median over ``--repeats`` blocks of each side's time per call and the ratio
(TorchRL's or torch's time over rlpipe's: above 1, rlpipe's is faster).

    python benchmarks/reimplemented.py
    python benchmarks/reimplemented.py --repeats 3 --min-time 0.2

Writes ``results/reimplemented.md`` and ``results/reimplemented.json``.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._runs import machine, per_call, timed_blocks  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def cases() -> dict[str, tuple[Callable[[], Any], Callable[[], Any]]]:
    """Each piece's ``(rlpipe's, TorchRL's or torch's)`` call, on the same inputs."""
    import torch
    from tensordict import TensorDict
    from torchrl.collectors import Collector
    from torchrl.modules import EGreedyModule

    from recipes import a3c
    from rlpipe.collectors import RolloutCollector
    from rlpipe.config import with_env_defaults
    from rlpipe.evaluation import evaluate
    from rlpipe.exploration import anneal
    from rlpipe.models import ActorCritic, PlainMLP, categorical_network, fast_policy
    from rlpipe.optim import clip_grad_norm
    from rlpipe.run_envs import episode_limit, make_eval_env, make_run_env

    torch.set_num_threads(1)
    cfg = with_env_defaults(a3c.Options(), a3c.ENV_DEFAULTS)
    worker_env = make_run_env(cfg, "worker", cfg.envs_per_worker)
    model = ActorCritic(worker_env, cfg.hidden, cfg.init)
    policy = fast_policy(model.actor)
    frames = cfg.envs_per_worker * cfg.t_max
    ours = iter(RolloutCollector(worker_env, policy, frames_per_batch=frames))
    other_env = make_run_env(cfg, "worker", cfg.envs_per_worker)
    theirs = iter(
        Collector(
            other_env,
            policy,
            frames_per_batch=frames,
            total_frames=-1,
            env_device="cpu",
            auto_register_policy_transforms=False,
        )
    )
    eval_env = make_eval_env(cfg, cfg.eval_episodes)
    limit = episode_limit(cfg)
    observation = torch.randn(cfg.envs_per_worker, 5)
    td = TensorDict({"observation": observation}, batch_size=[cfg.envs_per_worker])
    if categorical_network(model.actor) is None:
        raise SystemExit("error: A3C's actor is not a categorical make_policy actor")
    net = model.actor.module[0].module
    plain = PlainMLP(net)
    loss = sum(p.sum() for p in model.parameters())
    loss.backward()
    params = list(model.parameters())
    spec = worker_env.action_spec
    greedy_a = EGreedyModule(spec, eps_init=0.5, eps_end=0.1, annealing_num_steps=10**9)
    greedy_b = EGreedyModule(spec, eps_init=0.5, eps_end=0.1, annealing_num_steps=10**9)
    return {
        "A3C worker batch (128 frames)": (lambda: next(ours), lambda: next(theirs)),
        "evaluation (5 episodes)": (
            lambda: evaluate(policy, eval_env, max_steps=limit),
            lambda: evaluate(policy, eval_env, max_steps=limit, tensor_path=False),
        ),
        "policy step (16 rows)": (lambda: policy.act(observation), lambda: model.actor(td)),
        "actor network (16 rows)": (lambda: plain(observation), lambda: net(observation)),
        "gradient clipping (A3C's networks)": (
            lambda: clip_grad_norm(params, 1e9),
            lambda: torch.nn.utils.clip_grad_norm_(params, 1e9),
        ),
        "epsilon annealing (64 frames)": (
            lambda: anneal(greedy_a, 64),
            lambda: greedy_b.step(64),
        ),
    }


@dataclasses.dataclass
class Row:
    piece: str
    rlpipe_us: float
    upstream_us: float

    @property
    def ratio(self) -> float:
        return self.upstream_us / self.rlpipe_us


def measure(repeats: int, min_time: float) -> list[Row]:
    import torch

    rows = []
    for piece, (ours, theirs) in cases().items():
        times: tuple[list[float], list[float]] = ([], [])
        for _ in range(repeats):
            with torch.no_grad():
                times[0].append(per_call(ours, min_time))
                times[1].append(per_call(theirs, min_time))
        rows.append(
            Row(piece, 1e6 * statistics.median(times[0]), 1e6 * statistics.median(times[1]))
        )
        print(f"{piece}: {rows[-1].ratio:.2f}x", flush=True)
    return rows


def markdown(rows: list[Row], command: str, versions: str) -> str:
    lines = [
        "# rlpipe's own pieces against the ones they replace",
        "",
        f"`{command}` on {machine()}, {time.strftime('%Y-%m-%d')}, {versions}, one torch "
        "thread; the median over the blocks of each side's time per call.",
        "",
        "| piece | rlpipe us | TorchRL's / torch's us | speed-up |",
        "| --- | --- | --- | --- |",
    ]
    for r in rows:
        cells = [r.piece, f"{r.rlpipe_us:,.1f}", f"{r.upstream_us:,.1f}", f"{r.ratio:.2f}x"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = timed_blocks("reimplemented", __doc__, argv, min_time=0.5, out_dir=RESULTS)
    import tensordict
    import torch
    import torchrl

    versions = (
        f"torch {torch.__version__}, torchrl {torchrl.__version__}, "
        f"tensordict {tensordict.__version__}"
    )
    rows = measure(args.repeats, args.min_time)
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/reimplemented.py", *given])
    text = markdown(rows, command, versions)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "reimplemented.md").write_text(text)
    payload = {
        "command": command,
        "machine": machine(),
        "versions": versions,
        "rows": [{**dataclasses.asdict(r), "ratio": r.ratio} for r in rows],
    }
    (args.out_dir / "reimplemented.json").write_text(json.dumps(payload, indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
