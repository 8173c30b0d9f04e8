"""One learner update, timed: A3C's (the default batch of 16 envs x 8 steps = 128 frames), one
PPO minibatch step (256 frames), both with the default 64x64 actor and critic, and one DQN
gradient step (64 transitions, the default 256x256 Q-network and its frozen copy), on one thread.

For each it reports the whole step and its parts (targets, loss forward, backward with gradient
clipping, optimizer step), and a floor: the same arithmetic written as plain torch on tensors
(two MLPs, log-softmax, the losses, backward, the optimizer), with no TensorDict or module
plumbing, its blocks taking turns with the whole step's so that their ratio is one
measurement's (this machine's speed moves by up to 1.5x within an hour). With ``--baseline
REV`` the whole step is also timed with ``rlpipe``'s losses and ``rlpipe/estimators.py`` as
they were at git revision REV (the same actor, critic, batch and optimizer), interleaved with
the current code in the same process, and the ratio is reported.
The floor is also timed with its loss and optimizer step under ``torch.compile`` (inductor, on
this machine's C++ compiler), with the seconds its first call spends compiling and how far its
gradients are from eager ones: what compilation could give a plain-tensor hot path
(``--no-compile`` skips it).

    python benchmarks/update.py
    python benchmarks/update.py --baseline b6206a2 --no-compile

Writes ``results/update.md`` and ``results/update.json``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
import torch.nn.functional as F
import tyro
from torch import nn
from torchrl.collectors import Collector

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
from benchmarks._runs import baseline_tree, is_revision  # noqa: E402
from recipes import a3c, dqn, ppo  # noqa: E402
from rlpipe import losses  # noqa: E402
from rlpipe.estimators import NStepEstimator  # noqa: E402
from rlpipe.models import fast_policy, make_critic, make_policy, make_q_network  # noqa: E402
from rlpipe.optim import make_optimizer  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


@dataclass
class Options:
    baseline: str | None = None
    """Also time the whole step with rlpipe's losses at this git revision (for a ratio)."""
    repeats: int = 300
    """Steps per timed block."""
    blocks: int = 7
    """Timed blocks per measurement; the median block is reported."""
    out_dir: Path = RESULTS
    """Where update.md and update.json go."""
    compile: bool = True
    """Also time the plain-torch step with its loss and optimizer step under torch.compile
    (inductor; about 30 s of compilation per case on a 2-core machine)."""


def load_from(tree: Path, name: str) -> ModuleType:
    """``rlpipe/<name>.py`` (or the package ``rlpipe/<name>/``) of the checkout ``tree`` (a
    ``--baseline`` worktree), imported as a module of its own: its absolute rlpipe imports are
    this checkout's, a package's relative ones its own."""
    package = tree / "rlpipe" / name
    if package.is_dir():
        spec = importlib.util.spec_from_file_location(
            f"baseline_{name}", package / "__init__.py", submodule_search_locations=[str(package)]
        )
    else:
        spec = importlib.util.spec_from_file_location(f"baseline_{name}", f"{package}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@dataclass
class Baseline:
    revision: str
    losses: ModuleType
    estimators: ModuleType


def median_ms(step: Callable[[], Any], repeats: int, blocks: int) -> float:
    for _ in range(20):
        step()
    times = []
    for _ in range(blocks):
        start = time.perf_counter()
        for _ in range(repeats):
            step()
        times.append((time.perf_counter() - start) / repeats * 1e3)
    return statistics.median(times)


def backward_ms(
    forward: Callable[[], Any],
    params: list[nn.Parameter],
    max_norm: float,
    repeats: int,
    blocks: int,
) -> float:
    """Median block time of ``backward_clipped`` alone: each repeat runs ``forward()`` (a loss
    output) untimed, then times the backward pass and the clipping on it. Timed directly, not
    as forward-and-backward minus forward, which under load can come out negative."""

    def once() -> float:
        total = losses.total(forward())
        start = time.perf_counter()
        backward_clipped(total, params, max_norm)
        return time.perf_counter() - start

    for _ in range(20):
        once()
    times = [sum(once() for _ in range(repeats)) / repeats * 1e3 for _ in range(blocks)]
    return statistics.median(times)


def interleaved_ms(
    steps: dict[str, Callable[[], Any]], repeats: int, blocks: int
) -> dict[str, float]:
    """Median block time of each step, the blocks of the steps taking turns (so that a change in
    the machine's load falls on all of them alike)."""
    for step in steps.values():
        for _ in range(20):
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(blocks):
        for name, step in steps.items():
            start = time.perf_counter()
            for _ in range(repeats):
                step()
            times[name].append((time.perf_counter() - start) / repeats * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def collect(env: Any, actor: Any, frames: int) -> Any:
    collector = Collector(
        env,
        fast_policy(actor),
        frames_per_batch=frames,
        total_frames=frames,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    return batch


def plain_mlp(module: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(m.weight, m.bias) for m in module.modules() if isinstance(m, nn.Linear)]


def plain_forward(layers: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    for i, (weight, bias) in enumerate(layers):
        x = F.linear(x, weight, bias)
        if i < len(layers) - 1:
            x = torch.tanh(x)
    return x


def backward_clipped(total: torch.Tensor, params: list[nn.Parameter], max_norm: float) -> None:
    """The gradients of ``total`` alone (earlier ones dropped), clipped to ``max_norm``."""
    for param in params:
        param.grad = None
    total.backward()
    nn.utils.clip_grad_norm_(params, max_norm)


def plain_floor(
    plain_loss: Callable[[], torch.Tensor],
    params: list[nn.Parameter],
    optimizer: torch.optim.Optimizer,
    max_norm: float,
    cfg: Options,
) -> dict[str, Any]:
    """The plain-torch step (``plain_loss``, backward with clipping, ``optimizer``) with the
    loss and the optimizer step under ``torch.compile``: its first call's seconds (the
    compilation), its step time (blocks taking turns with the eager step's), and how far its
    gradients are from eager ones at the same weights (largest absolute difference)."""

    def step_with(loss_fn: Callable[[], torch.Tensor], step: Callable[[], Any]) -> None:
        backward_clipped(loss_fn(), params, max_norm)
        step()

    compiled_loss = torch.compile(plain_loss)
    compiled_step = torch.compile(optimizer.step)
    tick = time.perf_counter()
    try:
        step_with(compiled_loss, compiled_step)
    except Exception as error:  # an unusable compiler (no C++ toolchain) is a result to report
        return {"compile_error": f"{type(error).__name__}: {error}".splitlines()[0]}
    floor: dict[str, Any] = {"compile_s": time.perf_counter() - tick}

    def grads(loss_fn: Callable[[], torch.Tensor]) -> list[torch.Tensor]:
        backward_clipped(loss_fn(), params, max_norm)
        return [p.grad.clone() for p in params if p.grad is not None]

    eager_grads, compiled_grads = grads(plain_loss), grads(compiled_loss)
    floor["compiled_grad_max_diff"] = max(
        float((a - b).abs().max()) for a, b in zip(eager_grads, compiled_grads, strict=True)
    )
    times = interleaved_ms(
        {
            "eager": lambda: step_with(plain_loss, optimizer.step),
            "compiled": lambda: step_with(compiled_loss, compiled_step),
        },
        cfg.repeats,
        cfg.blocks,
    )
    floor["plain_compiled_ms"] = times["compiled"]
    floor["plain_eager_beside_compiled_ms"] = times["eager"]
    return floor


def timed(
    cfg: Options,
    steps: dict[str, Callable[[], Any]],
    plain_loss: Callable[[], torch.Tensor],
    params: list[nn.Parameter],
    optimizer: torch.optim.Optimizer,
    max_norm: float,
) -> dict[str, Any]:
    """The whole step of each of ``steps`` and of the plain-torch floor (``plain_loss``,
    backward with clipping, ``optimizer``), their blocks taking turns so that a ratio comes from
    one measurement; with ``cfg.compile``, the floor under ``torch.compile`` too
    (``plain_floor``)."""

    def plain() -> None:
        backward_clipped(plain_loss(), params, max_norm)
        optimizer.step()

    whole = interleaved_ms({**steps, "plain torch": plain}, cfg.repeats, cfg.blocks)
    floor = plain_floor(plain_loss, params, optimizer, max_norm, cfg) if cfg.compile else {}
    return {
        "whole_ms": {name: ms for name, ms in whole.items() if name != "plain torch"},
        "plain_torch_ms": whole["plain torch"],
        **floor,
    }


def a3c_case(cfg: Options, baseline: Baseline | None) -> dict[str, Any]:
    opts = a3c.Options()
    env = a3c.make_worker_env(opts, 0)
    model = a3c.ActorCritic(env, opts.hidden)
    batch = collect(env, model.actor, opts.envs_per_worker * opts.t_max)
    optimizer = make_optimizer(model.parameters(), opts.optimizer, lr=opts.lr, eps=opts.eps)
    estimator = NStepEstimator(gamma=opts.gamma, critic=model.critic)

    params = list(model.parameters())

    reward = batch.get(("next", "reward"))

    def step_with(gradients: Callable[[Any], Any]) -> Callable[[], None]:
        def step() -> None:
            # The update scales the batch's rewards (a new tensor under the key), so each
            # repeat puts the collected ones back; a worker's batch is fresh and never cloned.
            gradients(batch.set(("next", "reward"), reward))
            optimizer.step()

        return step

    loss = losses.a2c(
        model.actor, model.critic, value_coef=opts.value_coef, entropy_coef=opts.entropy_coef
    )
    steps = {"rlpipe": step_with(lambda b: a3c.gradients(params, b, estimator, loss, opts))}
    if baseline is not None:
        old_loss = baseline.losses.a2c(
            model.actor, model.critic, value_coef=opts.value_coef, entropy_coef=opts.entropy_coef
        )
        old_estimator = baseline.estimators.NStepEstimator(gamma=opts.gamma, critic=model.critic)

        def old_gradients(b: Any) -> None:
            if hasattr(baseline.losses, "actor_critic_gradients"):
                baseline.losses.actor_critic_gradients(params, b, old_estimator, old_loss, opts)
                return
            # The update as it was until 809ad49: the model's modules walked for its parameters.
            old_estimator(b.set(("next", "reward"), b.get(("next", "reward")) * opts.reward_scale))
            out = old_loss(b)
            model.zero_grad(set_to_none=True)
            baseline.losses.total(out).backward()
            nn.utils.clip_grad_norm_(model.parameters(), opts.max_grad_norm)

        steps["baseline"] = step_with(old_gradients)

    prepared = batch.clone()
    prepared.set(("next", "reward"), prepared.get(("next", "reward")) * opts.reward_scale)
    estimator(prepared)

    forward_ms = median_ms(lambda: loss(prepared), cfg.repeats, cfg.blocks)
    parts = {
        "n-step targets": median_ms(lambda: estimator(batch.clone()), cfg.repeats, cfg.blocks),
        "loss forward": forward_ms,
        "backward and clipping": backward_ms(
            lambda: loss(prepared), params, opts.max_grad_norm, cfg.repeats, cfg.blocks
        ),
        "optimizer step": median_ms(optimizer.step, cfg.repeats, cfg.blocks),
    }

    actor_layers = plain_mlp(model.actor)
    critic_layers = plain_mlp(model.critic)
    obs = batch["observation"].reshape(-1, 5)
    next_obs = batch["next", "observation"].reshape(-1, 5)
    action = batch["action"].reshape(-1)
    scaled = batch["next", "reward"].reshape(opts.envs_per_worker, opts.t_max) * opts.reward_scale
    done = batch["next", "done"].reshape(opts.envs_per_worker, opts.t_max)

    def plain_loss() -> torch.Tensor:
        with torch.no_grad():
            bootstrap = plain_forward(critic_layers, next_obs).reshape(scaled.shape)
            returns = torch.empty_like(scaled)
            running = bootstrap[:, -1]
            for t in range(opts.t_max - 1, -1, -1):
                running = torch.where(done[:, t], bootstrap[:, t], running)
                running = scaled[:, t] + opts.gamma * running
                returns[:, t] = running
        value = plain_forward(critic_layers, obs).reshape(-1)
        target = returns.reshape(-1)
        advantage = (target - value).detach()
        log_probs = F.log_softmax(plain_forward(actor_layers, obs), -1)
        chosen = log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
        return (
            -(chosen * advantage).mean()
            + opts.value_coef * F.mse_loss(value, target)
            - opts.entropy_coef * entropy
        )

    return {
        "what": "A3C learner update (16 envs x 8 steps = 128 frames)",
        "parts_ms": parts,
        **timed(cfg, steps, plain_loss, params, optimizer, opts.max_grad_norm),
    }


def ppo_case(cfg: Options, baseline: Baseline | None) -> dict[str, Any]:
    opts = ppo.Options()
    env = envs.make_env("cartpole-balance", num_envs=16, seed=0, discrete_actions=3)
    actor = make_policy(env, hidden=opts.hidden)
    critic = make_critic(env, hidden=opts.hidden)
    model = nn.ModuleDict({"actor": actor, "critic": critic})
    minibatch = collect(env, actor, 256).reshape(-1)
    minibatch["advantage"] = torch.randn(256, 1)
    minibatch["value_target"] = torch.randn(256, 1)
    params = list(model.parameters())
    optimizer = make_optimizer(params, "adam", lr=opts.lr, eps=1e-8, fused=True)

    def step_with(loss: Any) -> Callable[[], None]:
        def step() -> None:
            backward_clipped(losses.total(loss(minibatch)), params, opts.max_grad_norm)
            optimizer.step()

        return step

    common = {"value_coef": opts.value_coef, "entropy_coef": opts.entropy_coef}
    loss = losses.ppo_clip(actor, critic, epsilon=opts.epsilon, **common)
    steps = {"rlpipe": step_with(loss)}
    if baseline is not None:
        steps["baseline"] = step_with(
            baseline.losses.ppo_clip(actor, critic, epsilon=opts.epsilon, **common)
        )

    forward_ms = median_ms(lambda: loss(minibatch), cfg.repeats, cfg.blocks)
    parts = {
        "loss forward": forward_ms,
        "backward and clipping": backward_ms(
            lambda: loss(minibatch), params, opts.max_grad_norm, cfg.repeats, cfg.blocks
        ),
        "optimizer step": median_ms(optimizer.step, cfg.repeats, cfg.blocks),
    }

    actor_layers, critic_layers = plain_mlp(actor), plain_mlp(critic)
    obs = minibatch["observation"]
    action = minibatch["action"]
    old_log_prob = minibatch["action_log_prob"]
    advantage = minibatch["advantage"].reshape(-1)
    target = minibatch["value_target"].reshape(-1)

    def plain_loss() -> torch.Tensor:
        log_probs = F.log_softmax(plain_forward(actor_layers, obs), -1)
        ratio = (log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1) - old_log_prob).exp()
        clipped = ratio.clamp(1 - opts.epsilon, 1 + opts.epsilon)
        surrogate = -torch.min(ratio * advantage, clipped * advantage).mean()
        value = plain_forward(critic_layers, obs).reshape(-1)
        total = surrogate + opts.value_coef * F.mse_loss(value, target)
        if opts.entropy_coef == 0.0:  # PPO's default: plain code would leave the term out
            return total
        entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
        return total - opts.entropy_coef * entropy

    return {
        "what": "PPO minibatch step (256 frames)",
        "parts_ms": parts,
        **timed(cfg, steps, plain_loss, params, optimizer, opts.max_grad_norm),
    }


def dqn_case(cfg: Options, baseline: Baseline | None) -> dict[str, Any]:
    opts = dqn.Options(env="cartpole-balance")
    env = envs.make_env("cartpole-balance", num_envs=opts.num_envs, seed=0, discrete_actions=3)
    qnet = make_q_network(env, hidden=opts.hidden)
    buffer = dqn.make_buffer(opts, Path(tempfile.mkdtemp()))
    buffer.extend(dqn.transitions(env.rollout(256, break_when_any_done=False)))
    params = list(qnet.parameters())
    optimizer = torch.optim.Adam(params, lr=opts.lr)

    def step_with(loss: Any) -> Callable[[], None]:
        def step() -> None:
            dqn.gradient_step(buffer, loss, qnet, optimizer, opts)

        return step

    target = losses.TargetNetwork(qnet, period=opts.target_period)
    loss = losses.dqn(qnet, target, gamma=opts.gamma, loss=opts.loss)
    steps = {"rlpipe": step_with(loss)}
    if baseline is not None:
        old_target = baseline.losses.TargetNetwork(qnet, period=opts.target_period)
        steps["baseline"] = step_with(
            baseline.losses.dqn(qnet, old_target, gamma=opts.gamma, loss=opts.loss)
        )

    sample = buffer.sample()

    forward_ms = median_ms(lambda: loss(sample), cfg.repeats, cfg.blocks)
    parts = {
        "replay sample": median_ms(buffer.sample, cfg.repeats, cfg.blocks),
        "loss forward": forward_ms,
        "backward and clipping": backward_ms(
            lambda: loss(sample), params, opts.max_grad_norm, cfg.repeats, cfg.blocks
        ),
        "optimizer step": median_ms(optimizer.step, cfg.repeats, cfg.blocks),
    }

    online, frozen = plain_mlp(qnet), plain_mlp(target.network)
    obs, action = sample["observation"], sample["action"].long()
    next_obs = sample["next", "observation"]
    reward = sample["next", "reward"].reshape(-1)
    not_terminated = 1.0 - sample["next", "terminated"].reshape(-1).float()

    def plain_loss() -> torch.Tensor:
        q = plain_forward(online, obs).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            bootstrap = plain_forward(frozen, next_obs).max(-1).values
            y = reward + opts.gamma * not_terminated * bootstrap
        return F.smooth_l1_loss(q, y)

    return {
        "what": "DQN gradient step (64 transitions)",
        "parts_ms": parts,
        **timed(cfg, steps, plain_loss, params, optimizer, opts.max_grad_norm),
    }


def table(results: list[dict[str, Any]], baseline: str | None) -> str:
    head = "| step | rlpipe ms |"
    rule = "| --- | --- |"
    if baseline is not None:
        head += f" losses, estimators at {baseline} ms | speed-up |"
        rule += " --- | --- |"
    head += " plain torch ms | rlpipe / plain torch |"
    rule += " --- | --- |"
    compiled = any("plain_compiled_ms" in r or "compile_error" in r for r in results)
    if compiled:
        head += " plain torch, torch.compile ms | compilation s |"
        rule += " --- | --- |"
    head += " parts (ms) |"
    rule += " --- |"
    rows = [head, rule]
    for r in results:
        new = r["whole_ms"]["rlpipe"]
        row = f"| {r['what']} | {new:.2f} |"
        if baseline is not None:
            old = r["whole_ms"]["baseline"]
            row += f" {old:.2f} | {old / new:.2f}x |"
        row += f" {r['plain_torch_ms']:.2f} | {new / r['plain_torch_ms']:.2f}x |"
        if compiled:
            if "plain_compiled_ms" in r:
                row += f" {r['plain_compiled_ms']:.2f} | {r['compile_s']:.1f} |"
            else:
                row += f" failed: {r.get('compile_error', 'not run')} | - |"
        parts = "; ".join(f"{k} {v:.2f}" for k, v in r["parts_ms"].items())
        row += f" {parts} |"
        rows.append(row)
    return "\n".join(rows)


def main(cfg: Options) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    baseline = None
    if cfg.baseline is not None and not is_revision(cfg.baseline):
        raise SystemExit(
            f"error: --baseline must be a git revision of {ROOT}, got {cfg.baseline!r} (say "
            "HEAD~3 or a hash from git log)"
        )
    with baseline_tree(cfg.baseline) as tree:
        if tree is not None:
            losses_at, estimators_at = load_from(tree, "losses"), load_from(tree, "estimators")
            baseline = Baseline(cfg.baseline, losses_at, estimators_at)
    # An empty inductor cache, so that the compilation time is a first run's, not a cached one.
    with tempfile.TemporaryDirectory(prefix="update-inductor-") as cache:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache
        results = [a3c_case(cfg, baseline), ppo_case(cfg, baseline), dqn_case(cfg, baseline)]
    text = table(results, cfg.baseline)
    machine = f"{platform.machine()}, {torch.get_num_threads()} torch thread"
    command = (
        "python benchmarks/update.py"
        + (f" --baseline {cfg.baseline}" if cfg.baseline else "")
        + ("" if cfg.compile else " --no-compile")
    )
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    (cfg.out_dir / "update.md").write_text(
        f"# One learner update\n\n`{command}` on {machine}, torch {torch.__version__}; median of "
        f"{cfg.blocks} blocks of {cfg.repeats} steps.\n\n{text}\n"
    )
    (cfg.out_dir / "update.json").write_text(
        json.dumps(
            {"options": {**asdict(cfg), "out_dir": str(cfg.out_dir)}, "results": results},
            indent=2,
        )
    )
    print(text)
    return results


if __name__ == "__main__":
    main(tyro.cli(Options, description=__doc__))
