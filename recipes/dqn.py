"""DQN (Mnih et al. 2015): replay buffer, frozen target network, Huber loss, epsilon-greedy.

``--num-envs`` environments each take one step per collection under an epsilon-greedy policy
(TorchRL's ``EGreedyModule``, epsilon decaying linearly from ``--eps-start`` to ``--eps-end``
over ``--eps-frames``). The transitions go into a TorchRL replay buffer (TensorDict storage in
memory, or memory-mapped on disk with ``--buffer-storage memmap``; uniform or, with
``--prioritized``, proportional prioritized sampling), and after ``--learning-starts`` frames
every collection is followed by ``--updates-per-batch`` gradient steps on

    TDLoss: huber(Q(s, a), r + gamma (1 - terminated) max_a' Q'(s', a'))

with Q' the frozen target network, copied every ``--target-period`` updates (or moved softly
with ``--tau``). ``--double`` takes a* = argmax Q(s', .) from the online network (Double DQN);
``--dueling`` splits the network into V(s) and A(s, a) heads.

A buffer entry holds what the loss reads, nothing else: observation, action, next observation,
reward and terminated (53 bytes for a cart-pole transition). The buffer is not checkpointed
(it can be large); a resumed run refills it for ``--learning-starts`` frames before learning.

    python recipes/dqn.py
    python recipes/dqn.py --env CartPole-v1 --double --dueling
    python recipes/dqn.py --prioritized --buffer-storage memmap
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from rlpipe.config import CollectorOptions, EnvDefaults, EnvOptions, LearnerOptions, ScheduleOptions
from rlpipe.harness import parse, run, setup
from rlpipe.options import FRACTION, POSITIVE, UNIT, OptionError, check_positive

ENV_DEFAULTS: EnvDefaults = {
    "*": {"lr_schedule": "cooldown"},
    "cartpole": {"total_frames": 300_000},
    "cartpole-balance": {"total_frames": 150_000},
    "CartPole-v1": {"total_frames": 60_000},
    "maze": {"total_frames": 30_000},
}

STORED_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
)
"""What a replay-buffer entry holds: exactly what ``TDLoss`` reads."""


@dataclass
class Options(ScheduleOptions, EnvOptions, CollectorOptions, LearnerOptions):
    eval_every: int = 20_000
    """Evaluate the greedy policy every this many frames."""
    num_envs: int = 8
    """Environments stepped together; each collection is one step of each."""
    updates_per_batch: int = 4
    """Gradient steps after each collection of num_envs frames."""
    batch_size: int = 64
    """Transitions per gradient step."""
    buffer_size: int = 100_000
    """Replay buffer capacity in transitions (the oldest are overwritten)."""
    buffer_storage: Literal["memory", "memmap"] = "memory"
    """memory: tensors in RAM; memmap: memory-mapped files under the run directory, so a
    buffer larger than RAM lives on disk."""
    prioritized: bool = False
    """Proportional prioritized replay (Schaul et al. 2016) with importance weights."""
    priority_alpha: Annotated[float, UNIT] = 0.6
    """How strongly priorities skew sampling (0: uniform)."""
    priority_beta: Annotated[float, UNIT] = 0.4
    """Importance-weight exponent (1: full correction)."""
    learning_starts: int = 1_000
    """Frames collected before the first gradient step."""
    lr: float = 2.3e-3
    """Adam's learning rate."""
    target_period: int = 128
    """Copy the online network into the target every this many updates."""
    tau: Annotated[float | None, FRACTION] = None
    """Instead of periodic copies, move the target by this fraction every update (Polyak)."""
    double: bool = False
    """Double DQN targets."""
    dueling: bool = False
    """Dueling network: Q = V + A - mean(A)."""
    loss: Literal["huber", "mse"] = "huber"
    """TD loss: huber (smooth L1, DQN's) or mse."""
    eps_start: Annotated[float, UNIT] = 1.0
    """Initial exploration rate."""
    eps_end: Annotated[float, UNIT] = 0.04
    """Final exploration rate."""
    eps_frames: int = 8_000
    """Frames over which epsilon decays linearly."""
    max_grad_norm: Annotated[float, POSITIVE] = 10.0
    """Clip each gradient step to this global norm."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the Q-network."""

    def check(self) -> None:
        super().check()
        if self.env.startswith("cartpole-") and self.discrete_actions == 0:
            raise OptionError(
                "DQN needs discrete actions: --discrete-actions must be >= 2 for the cart-pole "
                "tasks, got 0 (the continuous force)"
            )
        check_positive(
            self,
            "num_envs",
            "updates_per_batch",
            "batch_size",
            "buffer_size",
            "target_period",
            "eps_frames",
        )
        if self.learning_starts < 0:
            raise OptionError(f"--learning-starts must be >= 0, got {self.learning_starts}")
        if self.batch_size > self.buffer_size:
            raise OptionError(
                f"--batch-size {self.batch_size} cannot exceed --buffer-size {self.buffer_size}"
            )


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)  # --help and a bad option answer before torch

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    PrioritizedSampler,
    TensorDictReplayBuffer,
)
from torchrl.modules import EGreedyModule

from rlpipe import losses
from rlpipe.collectors import make_collector
from rlpipe.exploration import anneal
from rlpipe.models import is_discrete, make_q_network
from rlpipe.optim import clip_grad_norm, make_optimizer, set_lr
from rlpipe.run_envs import make_envs
from rlpipe.schedules import LearningRate
from rlpipe.trainer import Trainer


def make_buffer(cfg: Options, run_dir: Path) -> TensorDictReplayBuffer:
    """The replay buffer the options ask for (memory or memmap storage, uniform or prioritized)."""
    storage: LazyTensorStorage | LazyMemmapStorage
    if cfg.buffer_storage == "memmap":
        storage = LazyMemmapStorage(cfg.buffer_size, scratch_dir=run_dir / "replay")
    else:
        storage = LazyTensorStorage(cfg.buffer_size, device=cfg.device)
    sampler = (
        PrioritizedSampler(cfg.buffer_size, alpha=cfg.priority_alpha, beta=cfg.priority_beta)
        if cfg.prioritized
        else None
    )
    kwargs = {"sampler": sampler} if sampler is not None else {}
    return TensorDictReplayBuffer(storage=storage, batch_size=cfg.batch_size, **kwargs)


def transitions(batch: TensorDictBase) -> TensorDictBase:
    """A collected ``[envs, time]`` batch as flat buffer entries holding ``STORED_KEYS`` only."""
    return batch.reshape(-1).select(*STORED_KEYS)


def main(cfg: Options) -> dict[str, Any]:
    """Train DQN; return the summary (also written to summary.json in the run directory)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    env, eval_env = make_envs(cfg, cfg.num_envs)
    if not is_discrete(env):
        raise OptionError(f"DQN needs discrete actions; {cfg.env} has a continuous action space")
    qnet = make_q_network(env, hidden=cfg.hidden, dueling=cfg.dueling).to(cfg.device)
    target = losses.TargetNetwork(qnet, period=cfg.target_period, tau=cfg.tau)
    exploration = EGreedyModule(
        env.action_spec_unbatched,
        eps_init=cfg.eps_start,
        eps_end=cfg.eps_end,
        annealing_num_steps=cfg.eps_frames,
    ).to(cfg.device)
    policy = TensorDictSequential(qnet, exploration)
    loss = losses.dqn(qnet, target, gamma=cfg.gamma, double=cfg.double, loss=cfg.loss)
    optimizer = make_optimizer(qnet.parameters(), "adam", lr=cfg.lr, eps=cfg.eps)
    lr = LearningRate.of(cfg)
    trainer = Trainer(
        "dqn",
        cfg,
        state={"qnet": qnet, "target": target, "exploration": exploration, "optimizer": optimizer},
        eval_policy=qnet,
        eval_env=eval_env,
    )
    buffer = make_buffer(cfg, trainer.run.dir)
    learning_starts = trainer.frames + cfg.learning_starts if cfg.resume else cfg.learning_starts
    out: TensorDictBase | None = None
    collector = functools.partial(make_collector, cfg, env, policy, frames_per_batch=cfg.num_envs)
    with trainer:
        for batch in trainer.batches(collector, cfg.num_envs):
            with trainer.time("buffer"):
                buffer.extend(transitions(batch))
            anneal(exploration, batch.numel())
            updates = 0
            set_lr(optimizer, lr(trainer.frames))
            if trainer.frames + batch.numel() >= learning_starts:
                with trainer.time("update"):
                    for _ in range(cfg.updates_per_batch):
                        out = gradient_step(buffer, loss, qnet, optimizer, cfg)
                        target.update(qnet)
                        updates += 1
            stats = {
                "train/epsilon": exploration.eps.item(),
                "train/buffer": len(buffer),
                "train/lr": optimizer.param_groups[0]["lr"],
            }
            if out is not None:
                stats.update(losses.metrics(out))
            trainer.step(batch, stats, updates=updates)
    return trainer.finish(
        buffer_bytes_per_transition=bytes_per_transition(buffer),
    )


def gradient_step(
    buffer: TensorDictReplayBuffer,
    loss: losses.LossSum,
    qnet: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    cfg: Options,
) -> TensorDictBase:
    """One sampled minibatch, one optimizer step; priorities updated when prioritized."""
    sample = buffer.sample().to(cfg.device)
    out = loss(sample)
    optimizer.zero_grad(set_to_none=True)
    losses.total(out).backward()
    clip_grad_norm(qnet.parameters(), cfg.max_grad_norm)
    optimizer.step()
    if cfg.prioritized:
        sample.set("td_error", out["sample_td_error"])
        buffer.update_tensordict_priority(sample)
    return out


def bytes_per_transition(buffer: TensorDictReplayBuffer) -> float | None:
    """Bytes the storage holds per transition slot (None before anything was stored)."""
    if len(buffer.storage) == 0:
        return None
    slot = buffer.storage[0:1]
    return float(sum(t.numel() * t.element_size() for t in slot.values(True, True)))


if __name__ == "__main__":
    run(main, cfg)
