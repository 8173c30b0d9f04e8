"""GA3C: A3C's update made by one learner on batches from asynchronous collector workers
(Babaeizadeh et al. 2017, "Reinforcement Learning through Asynchronous Advantage Actor-Critic on
a GPU").

In A3C (recipes/a3c.py) every worker computes a gradient and steps the shared weights itself.
Here the ``--workers`` processes (TorchRL's ``MultiAsyncCollector``, or Ray actors with
``--collector-backend ray``) only act: each steps its ``--envs-per-worker`` envs for
``--t-max`` steps with the learner's latest weights and sends the batch, and the learner makes
A3C's n-step actor-critic update on each batch as it arrives, first ready, first served. A batch
may have been collected with weights some updates old and nothing corrects for it: the policy
lag GA3C names (``train/staleness`` logs it). The options, per-env defaults, loss and gradient
are A3C's; a dead worker is replaced as in A3C (``--max-restarts``). The learner's loop runs
inside ``supervise``: TorchRL's collectors cannot restart one worker, so a collector whose
worker died is started again and the loop goes on with it.

    python recipes/ga3c.py
    python recipes/ga3c.py --workers 2 --env CartPole-v1
    python recipes/ga3c.py --collector-backend ray --ray-address auto --workers 8
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from recipes import a3c
from rlpipe import losses
from rlpipe.collectors import CollectorBackendOptions, async_workers
from rlpipe.collectors.rollout import whole_batches
from rlpipe.estimators import NStepEstimator
from rlpipe.harness import parse, run, setup
from rlpipe.models import ActorCritic, VersionedPolicy, fast_policy
from rlpipe.optim import make_optimizer, set_lr
from rlpipe.processes.forkserver import fork_worker_server
from rlpipe.processes.workers import supervise
from rlpipe.run_envs import action_repeat, make_eval_env
from rlpipe.schedules import LearningRate
from rlpipe.trainer import Trainer

ENV_DEFAULTS = a3c.ENV_DEFAULTS


@dataclass
class Options(CollectorBackendOptions, a3c.Options):
    """A3C's options, and where the collector workers run."""


def main(cfg: Options) -> dict[str, Any]:
    """Train GA3C; return the summary (also written to summary.json in the run directory)."""
    cfg = setup(cfg, ENV_DEFAULTS)
    eval_env = make_eval_env(cfg, cfg.eval_episodes)
    model = ActorCritic(eval_env, cfg.hidden, cfg.init)
    params = list(model.parameters())
    optimizer = make_optimizer(params, cfg.optimizer, lr=cfg.lr, eps=cfg.eps)
    estimator = NStepEstimator(gamma=cfg.gamma, critic=model.critic)
    loss = losses.a2c(
        model.actor, model.critic, value_coef=cfg.value_coef, entropy_coef=cfg.entropy_coef
    )
    lr = LearningRate.of(cfg)
    frames_per_batch = cfg.envs_per_worker * cfg.t_max
    trainer = Trainer(
        "ga3c",
        cfg,
        state={"model": model, "optimizer": optimizer},
        eval_policy=fast_policy(model.actor),
        eval_env=eval_env,
        counters={"worker_restarts": 0},
    )

    def start(generation: int) -> Any:
        """The workers (``generation`` counts those replaced before), acting with the
        learner's weights, which they share."""
        env_fns = [
            functools.partial(a3c.make_worker_env, cfg, rank, generation)
            for rank in range(cfg.workers)
        ]
        total = whole_batches(trainer.remaining, frames_per_batch)
        policy = VersionedPolicy(model)
        return async_workers(
            cfg, env_fns, policy, frames_per_batch=frames_per_batch, total_frames=total
        )

    def learn(collector: Any) -> None:
        for batch in trainer.timed(collector, "wait"):
            with trainer.time("update"):
                out, grad_norm = a3c.gradients(params, batch, estimator, loss, cfg)
                set_lr(optimizer, lr(trainer.frames, trainer.best_return))
                optimizer.step()
                model.version.fill_(trainer.updates + 1)
            metrics = None
            if trainer.log_due:
                metrics = {
                    **losses.metrics(out),
                    **VersionedPolicy.staleness(batch, trainer.updates),
                    "train/grad_norm": float(grad_norm),
                    "train/lr": optimizer.param_groups[0]["lr"],
                }
            trainer.step(batch, metrics, updates=1)

    if trainer.remaining:
        with trainer:
            supervise(trainer, cfg.max_restarts, start, learn)
    return trainer.finish(
        lr_schedule=cfg.lr_schedule,
        workers=cfg.workers,
        action_repeat=action_repeat(cfg),
        worker_restarts=int(trainer.counters["worker_restarts"]),
    )


if __name__ == "__main__":
    cfg = parse(Options, ENV_DEFAULTS, __doc__)
    if cfg.collector_backend == "process":
        fork_worker_server()  # TorchRL's workers start from a copy of this process
    run(main, cfg)
