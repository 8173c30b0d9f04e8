"""A recipe to copy: one-step actor-critic (Sutton & Barto 2018, section 13.5), batched.

``--num-envs`` environments step together for ``--steps-per-env`` steps; each step's advantage
is the TD(0) error of the critic,

    delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t),

(TorchRL's TD(0) estimator, bootstrapped at truncation too), and one gradient step of

    PolicyGradient + value_coef * ValueLoss - entropy_coef(frames) * Entropy

updates actor and critic, the entropy bonus annealed linearly to 0 over ``--entropy-frames``
(a ``rlpipe.schedules.Schedule`` as a loss weight).

This file is the README's recipe template: copied anywhere and run unchanged, it trains,
resumes (``--resume RUN_DIR``), and its runs play (``python -m rlpipe.play RUN_DIR``) and plot
(``python -m rlpipe.plot RUN_DIR``) as the built-in recipes' do.

    python recipes/template.py
    python recipes/template.py --env cartpole-balance --total-frames 400000
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Annotated, Any

from rlpipe.config import CollectorOptions, EnvDefaults, EnvOptions
from rlpipe.harness import parse, run, setup
from rlpipe.options import NON_NEGATIVE, POSITIVE, UNIT, check_layers, check_positive

ENV_DEFAULTS: EnvDefaults = {
    "*": {"total_frames": 200_000},
    "cartpole": {"total_frames": 1_000_000, "action_repeat": 2},
    "maze": {"total_frames": 50_000},
}
"""Each env's budget (and the cart-pole's action repeat, a3c.py's): the recipe's choices."""


@dataclass
class Options(EnvOptions, CollectorOptions):
    num_envs: int = 16
    """Environments stepped together; a batch is num_envs * steps_per_env frames."""
    steps_per_env: int = 4
    """Steps per env per update."""
    gamma: Annotated[float, UNIT] = 0.99
    """Discount of the TD(0) target."""
    lr: Annotated[float, POSITIVE] = 1e-3
    """Adam's learning rate."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the actor and of the critic."""
    value_coef: Annotated[float, NON_NEGATIVE] = 0.5
    """Weight of the critic's regression."""
    entropy_coef: Annotated[float, NON_NEGATIVE] = 0.01
    """Weight of the entropy bonus at the start, annealed linearly to 0."""
    entropy_frames: int = 100_000
    """Frames over which the entropy bonus anneals to 0."""
    max_grad_norm: Annotated[float, POSITIVE] = 0.5
    """Clip the gradient to this norm."""

    def check(self) -> None:
        super().check()
        check_positive(self, "num_envs", "steps_per_env", "entropy_frames")
        check_layers(self.hidden)


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)  # --help and a bad option answer before torch

import torch

from rlpipe import losses
from rlpipe.collectors import make_collector
from rlpipe.estimators import td0
from rlpipe.models import ActorCritic, fast_policy
from rlpipe.optim import clip_grad_norm
from rlpipe.run_envs import make_envs
from rlpipe.schedules import Schedule
from rlpipe.trainer import Trainer


def main(cfg: Options) -> dict[str, Any]:
    """Train the one-step actor-critic; return the summary (also in the run's summary.json)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    env, eval_env = make_envs(cfg, cfg.num_envs)
    model = ActorCritic(env, cfg.hidden).to(cfg.device)
    params = list(model.parameters())
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    estimator = td0(gamma=cfg.gamma, critic=model.critic)
    entropy_coef = Schedule(cfg.entropy_coef, 0.0, length=cfg.entropy_frames)
    loss = (
        losses.PolicyGradient(model.actor)
        + cfg.value_coef * losses.ValueLoss(model.critic)
        - entropy_coef * losses.Entropy(model.actor)
    )
    state = {"model": model, "optimizer": optimizer}
    trainer = Trainer(
        "template", cfg, state=state, eval_policy=fast_policy(model.actor), eval_env=eval_env
    )
    frames_per_batch = cfg.num_envs * cfg.steps_per_env
    collector = functools.partial(
        make_collector, cfg, env, fast_policy(model.actor), frames_per_batch=frames_per_batch
    )
    with trainer:
        for batch in trainer.batches(collector, frames_per_batch):
            with trainer.time("update"):
                with torch.no_grad():
                    estimator(batch)  # value_target, advantage = delta_t
                out = loss.progress(frames=trainer.frames)(batch)
                optimizer.zero_grad(set_to_none=True)
                losses.total(out).backward()
                grad_norm = clip_grad_norm(params, cfg.max_grad_norm)
                optimizer.step()
            stats = {**losses.metrics(out), "train/grad_norm": float(grad_norm)}
            trainer.step(batch, stats, updates=1)
    return trainer.finish()


if __name__ == "__main__":
    run(main, cfg)
