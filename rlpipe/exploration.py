"""Exploration: epsilon-greedy's annealing (``anneal``), and a bonus, random network
distillation (Burda et al. 2018, "Exploration by Random Network Distillation").

A fixed, randomly initialised *target* network maps an observation to a feature vector; a
*predictor* network is trained to output the same vector (``rlpipe.losses.Distillation``, a
loss term like any other). On observations like those it has been trained on the predictor's
error is small, on new ones large: the error is a novelty bonus, the *intrinsic reward*.

As in the paper, observations are whitened by a running mean and standard deviation (then
clipped to [-5, 5]) before both networks, and the intrinsic reward is divided by a running
estimate of the standard deviation of the discounted intrinsic return, so its scale does not
drift as the predictor improves. Intrinsic returns are non-episodic: the running return, and
the intrinsic value estimate in the recipes, ignore episode ends.

    rnd = RND(observation_size=5)
    rnd.intrinsic_reward(batch)         # writes ("next", "intrinsic_reward"), [N, T, 1]
    loss = ppo_clip(actor, critic) + Distillation(rnd)
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import EGreedyModule

from rlpipe.estimators import check_gamma
from rlpipe.models import Hidden, mlp

INTRINSIC_REWARD = ("next", "intrinsic_reward")
"""Where ``RND.intrinsic_reward`` writes the bonus of each step, ``[N, T, 1]``."""


def anneal(exploration: EGreedyModule, frames: int) -> None:
    """``exploration.step(frames)`` to the bit: epsilon moves down by ``(eps_init - eps_end) /
    annealing_num_steps`` per frame, rounded to float32 at each frame, and stops at
    ``eps_end``. TorchRL's ``step`` runs four tensor operations per frame, which over a
    tabular batch cost more than the maze's step; this runs the same float32 arithmetic on
    NumPy scalars."""
    decrement = (exploration.eps_init - exploration.eps_end) / exploration.annealing_num_steps
    eps, end, down = (
        np.float32(value.item()) for value in (exploration.eps, exploration.eps_end, decrement)
    )
    for _ in range(frames):
        eps = max(end, eps - down)
    exploration.eps.fill_(float(eps))


class RunningMeanStd(nn.Module):
    """Running mean and (population) variance of samples of shape ``shape``, updated with
    batches by Chan et al.'s parallel rule: the same mean and variance as over all samples seen
    at once. Starts at mean 0, variance 1, with no samples counted."""

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    def update(self, samples: torch.Tensor) -> None:
        """Count ``samples``, ``[..., *shape]``: every leading index is one sample."""
        flat = samples.detach().to(self.mean).reshape(-1, *self.mean.shape)
        n = flat.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = flat.mean(0), flat.var(0, unbiased=False)
        if self.count == 0:
            self.mean.copy_(batch_mean)
            self.var.copy_(batch_var)
            self.count.fill_(n)
            return
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def normalize(self, x: torch.Tensor, clip: float | None = None) -> torch.Tensor:
        """``(x - mean) / std``, clipped to [-clip, clip] when ``clip`` is given."""
        z = (x - self.mean.to(x)) / (self.var.to(x) + 1e-8).sqrt()
        return z if clip is None else z.clamp(-clip, clip)


class RND(nn.Module):
    """Random network distillation's target, predictor and running statistics.

    Args:
        observation_size: length of the float ``observation`` vector.
        hidden: hidden widths of both networks (tanh MLPs).
        features: length of the target's output.
        gamma: discount of the running intrinsic return whose standard deviation scales the
            reward.
        key: the observation entry both networks read (``("next", key)`` for the bonus).
    """

    def __init__(
        self,
        observation_size: int,
        *,
        hidden: Hidden = (64, 64),
        features: int = 32,
        gamma: float = 0.99,
        key: str = "observation",
    ) -> None:
        super().__init__()
        check_gamma(gamma)
        self.target = mlp(observation_size, features, hidden).requires_grad_(False)
        self.predictor = mlp(observation_size, features, hidden)
        self.observations = RunningMeanStd((observation_size,))
        self.returns = RunningMeanStd()
        self.gamma, self.key = gamma, key
        self.running_return: torch.Tensor | None = None
        """Each env's discounted intrinsic return so far, carried from batch to batch."""

    def error(self, observation: torch.Tensor) -> torch.Tensor:
        """The predictor's mean squared error against the target, one value per observation
        (``[...]`` of ``[..., observation_size]``), with gradients into the predictor."""
        z = self.observations.normalize(observation, clip=5.0)
        return (self.predictor(z) - self.target(z)).pow(2).mean(-1)

    @torch.no_grad()
    def intrinsic_reward(self, batch: TensorDictBase) -> TensorDictBase:
        """Write ``("next", "intrinsic_reward")`` into a ``[N, T]`` batch: the error on each
        step's next observation over the running standard deviation of the discounted
        intrinsic return. Updates the observation statistics (before the error) and the return
        statistics with this batch."""
        if batch.ndim != 2:
            raise ValueError(f"intrinsic_reward takes a [envs, time] batch, got {batch.shape}")
        observation = batch.get(("next", self.key))
        self.observations.update(observation)
        error = self.error(observation).to(torch.float64)
        envs, horizon = error.shape
        running = self.running_return
        if running is None or running.shape[0] != envs:
            running = torch.zeros(envs, dtype=torch.float64, device=error.device)
        returns = []
        for t in range(horizon):
            running = self.gamma * running + error[:, t]
            returns.append(running)
        self.running_return = running
        self.returns.update(torch.stack(returns, 1))
        reward = error / (self.returns.var + 1e-8).sqrt()
        batch.set(INTRINSIC_REWARD, reward.unsqueeze(-1).to(observation.dtype))
        return batch


def add_intrinsic_advantage(
    batch: TensorDictBase, rnd: RND, estimator: TensorDictModuleBase, coef: float
) -> TensorDictBase:
    """Random network distillation's two-stream advantage (Burda et al. 2018, section 2.3):
    write the bonus (``RND.intrinsic_reward``), estimate its advantage and value target with
    ``estimator`` (an advantage module over the intrinsic critic, e.g. ``rlpipe.estimators.gae``)
    on the bonus alone with no episode ends, store ``value_target_int`` and add ``coef`` times
    that advantage to the batch's ``advantage``. Call it without gradients, after the extrinsic
    ``advantage`` is in."""
    rnd.intrinsic_reward(batch)
    never = torch.zeros_like(batch.get(("next", "done")))
    stream = TensorDict(
        {
            rnd.key: batch.get(rnd.key),
            "next": {
                rnd.key: batch.get(("next", rnd.key)),
                "reward": batch.get(INTRINSIC_REWARD),
                "done": never,
                "terminated": never,
                "truncated": never,
            },
        },
        batch_size=batch.batch_size,
    )
    estimator(stream)
    batch.set("value_target_int", stream.get("value_target"))
    batch.set("advantage", batch.get("advantage") + coef * stream.get("advantage"))
    return batch
