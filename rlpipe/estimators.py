"""Value estimators: they read a batch ``[..., T]`` (time last, as collectors deliver it) and write
``"value_target"`` and ``"advantage"`` (``[..., T, 1]``).

Termination and truncation are kept apart: at a termination nothing is bootstrapped; at a
truncation (time limit) or at the end of the batch the return is cut and, where a critic is
given, completed with the value of the next state.

TD(0) and GAE are TorchRL's (``td0``, ``gae``); Monte Carlo returns-to-go and the n-step form of
A3C are written here, since TorchRL has neither in this form.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives.value import GAE, TD0Estimator

from rlpipe.models import tensor_network


def returns_to_go(
    reward: torch.Tensor,
    done: torch.Tensor,
    *,
    gamma: float,
    bootstrap: torch.Tensor | None = None,
) -> torch.Tensor:
    """``G_t = r_t + gamma * G_{t+1}`` along the time dimension (``-2`` of ``[..., T, 1]``).

    The sum stops after a step with ``done_t`` and after the last step of the batch; there
    ``G_t = r_t + gamma * bootstrap_t`` (``bootstrap`` is 0 when None). Pass
    ``bootstrap = (1 - terminated) * V(s_{t+1})`` for the n-step form that keeps termination and
    truncation apart.
    """
    if reward.shape != done.shape:
        raise ValueError(f"reward {list(reward.shape)} and done {list(done.shape)} must match")
    horizon = reward.shape[-2]
    cut = done.bool().clone()
    cut[..., -1, :] = True
    tail = torch.zeros_like(reward) if bootstrap is None else bootstrap.to(reward.dtype)
    rewards, cuts, tails = reward.unbind(-2), cut.unbind(-2), tail.unbind(-2)
    returns: list[torch.Tensor] = [rewards[-1]] * horizon
    running = tails[-1]
    for t in reversed(range(horizon)):
        running = rewards[t] + gamma * torch.where(cuts[t], tails[t], running)
        returns[t] = running
    return torch.stack(returns, -2)


def check_gamma(gamma: float) -> None:
    """A ValueError unless the discount ``gamma`` is in [0, 1]."""
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")


class MonteCarloEstimator(TensorDictModuleBase):
    """REINFORCE's causal returns-to-go, minus an optional baseline.

    ``value_target = G_t`` (no bootstrap: the return of what follows within the batch) and
    ``advantage = G_t - b``, with ``b`` = 0 (``baseline="none"``), the batch mean of ``G``
    (``"mean"``) or a critic's ``V(s_t)`` (pass the critic module). With ``mask_key``, only
    the steps where that boolean entry (``[..., T, 1]``) is true count in the mean: a batch of
    whole episodes padded with steps that belong to none.
    """

    def __init__(
        self,
        *,
        gamma: float,
        baseline: str | TensorDictModuleBase = "none",
        mask_key: str | None = None,
    ) -> None:
        super().__init__()
        check_gamma(gamma)
        if isinstance(baseline, str) and baseline not in ("none", "mean"):
            raise ValueError(f"baseline must be 'none', 'mean' or a critic, got {baseline!r}")
        self.gamma = gamma
        self.baseline = baseline
        self.mask_key = mask_key
        keys = [("next", "reward"), ("next", "done"), "observation"]
        self.in_keys = keys  # type: ignore[assignment]  # tensordict 0.15: one-element tuples
        self.out_keys = ["value_target", "advantage"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        G = returns_to_go(
            tensordict.get(("next", "reward")), tensordict.get(("next", "done")), gamma=self.gamma
        )
        if isinstance(self.baseline, TensorDictModuleBase):
            with torch.no_grad():
                b = self.baseline(tensordict.select(*self.baseline.in_keys).copy())["state_value"]
        elif self.baseline == "mean":
            b = G.mean() if self.mask_key is None else G[tensordict.get(self.mask_key)].mean()
        else:
            b = torch.zeros_like(G)
        tensordict.set("value_target", G)
        tensordict.set("advantage", G - b)
        return tensordict


class NStepEstimator(TensorDictModuleBase):
    """A3C's n-step returns (Mnih et al. 2016, Algorithm S3), bootstrapped from the critic.

    ``R_t = r_t + gamma * R_{t+1}`` inside the segment; where it is cut (end of the segment, or
    an episode's end) ``R_t = r_t + gamma * (1 - terminated_t) * V(s_{t+1})``: truncation
    bootstraps, termination does not. ``advantage = R_t - V(s_t)``, with V detached.
    """

    def __init__(self, *, gamma: float, critic: TensorDictModuleBase) -> None:
        super().__init__()
        check_gamma(gamma)
        self.gamma = gamma
        self.critic = critic
        inputs = [key for key in critic.in_keys if isinstance(key, str)]
        keys: list[str | tuple[str, str]] = [("next", "reward"), ("next", "done")]
        keys += [("next", "terminated"), *inputs, *(("next", key) for key in inputs)]
        self.in_keys = keys  # type: ignore[assignment]  # tensordict 0.15: one-element tuples
        self.out_keys = ["value_target", "advantage"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = list(self.critic.in_keys)
        network = tensor_network(self.critic)
        with torch.no_grad():
            # V(s_t) and V(s_{t+1}) in one critic call, on the two stacked along the batch dim
            if network is not None:
                net, key = network
                both = torch.cat([tensordict.get(key), tensordict.get(("next", key))])
                value, next_value = net(both).chunk(2)
            else:
                both = torch.cat([tensordict.select(*keys), tensordict.get("next").select(*keys)])
                value, next_value = self.critic(both)["state_value"].chunk(2)
        terminated = tensordict.get(("next", "terminated")).to(next_value.dtype)
        R = returns_to_go(
            tensordict.get(("next", "reward")),
            tensordict.get(("next", "done")),
            gamma=self.gamma,
            bootstrap=(1 - terminated) * next_value,
        )
        tensordict.set("value_target", R)
        tensordict.set("advantage", R - value)
        return tensordict


def td0(*, gamma: float, critic: TensorDictModuleBase) -> TD0Estimator:
    """TorchRL's TD(0): ``target = r + gamma (1 - terminated) V(s')``, advantage target - V."""
    check_gamma(gamma)
    return TD0Estimator(gamma=gamma, value_network=critic)


def gae(*, gamma: float, lmbda: float, critic: TensorDictModuleBase) -> GAE:
    """TorchRL's GAE (Schulman et al. 2016): ``A_t = sum_l (gamma lmbda)^l delta_{t+l}``."""
    check_gamma(gamma)
    if not 0.0 <= lmbda <= 1.0:
        raise ValueError(f"lmbda must be in [0, 1], got {lmbda}")
    return GAE(gamma=gamma, lmbda=lmbda, value_network=critic, average_gae=False)


def scale_rewards(batch: TensorDictBase, scale: float) -> TensorDictBase:
    """``batch`` with ``("next", "reward")`` multiplied by ``scale`` (``--reward-scale``), in
    place, before the targets are formed; ``episode_reward`` keeps the unscaled return."""
    if scale != 1.0:
        batch.set(("next", "reward"), batch.get(("next", "reward")) * scale)
    return batch
