"""The value terms: the critic's regression, TD losses with their target network, and RND's
predictor regression."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import QValueActor

from rlpipe.exploration import RND

from .base import REGRESSIONS, LossTerm, NestedKey, regression, state_values


class ValueLoss(LossTerm):
    """Critic regression: ``E[(V(s) - value_target)^2]`` (``"mse"``), or Huber (``"huber"``).

    ``"half_mse"``, ``0.5 sum (V(s) - target)^2``, makes one SGD step of size alpha on a table
    of values the tabular update ``V(s) += alpha (target - V(s))``. Each sample's term is
    weighted by the batch's ``_weight`` entry when it has one.
    """

    def __init__(
        self,
        critic: TensorDictModuleBase,
        *,
        loss: str = "mse",
        name: str = "value",
        target_key: str = "value_target",
    ) -> None:
        super().__init__()
        if loss not in REGRESSIONS:
            raise ValueError(f"loss must be one of {', '.join(REGRESSIONS)}, got {loss!r}")
        self.critic, self.loss, self.name, self.target_key = critic, loss, name, target_key

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        return (*self.critic.in_keys, self.target_key)

    def forward(self, batch: TensorDictBase) -> TensorDict:
        value = state_values(self.critic, batch)
        target = batch.get(self.target_key).detach().reshape(value.shape)
        return self.output(regression(value, target, self.loss, batch), value=value.detach().mean())


class Distillation(LossTerm):
    """Random network distillation's predictor regression (Burda et al. 2018): the mean over
    the batch of ``rnd.error(s')``, the predictor's squared error against the fixed random
    target on each step's next observation. Its gradient reaches the predictor only; added to
    a policy's loss it trains the novelty model the intrinsic reward reads
    (``rlpipe.exploration.RND``)."""

    def __init__(self, rnd: RND, *, name: str = "rnd") -> None:
        super().__init__()
        self.rnd, self.name = rnd, name

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        return (("next", self.rnd.key),)

    def forward(self, batch: TensorDictBase) -> TensorDict:
        error = self.rnd.error(batch.get(("next", self.rnd.key)))
        return self.output(error.mean())


class TargetNetwork(nn.Module):
    """A frozen copy of a network (DQN's target): no gradients, updated only by
    ``update(online)``.

    ``update(online)`` copies the online network's weights every ``period`` calls (hard, Mnih
    et al. 2015), or, with ``tau``, moves softly: ``theta' <- tau theta + (1 - tau) theta'``
    every call (Polyak). The copy is its only module: the online network is the caller's.
    """

    calls: torch.Tensor

    def __init__(self, online: nn.Module, *, period: int = 1, tau: float | None = None) -> None:
        super().__init__()
        if period < 1:
            raise ValueError(f"period must be >= 1, got {period}")
        if tau is not None and not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau}")
        self.network = copy.deepcopy(online).requires_grad_(False)
        self.period, self.tau = period, tau
        self.register_buffer("calls", torch.zeros((), dtype=torch.int64))

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self.network(batch)

    @torch.no_grad()
    def update(self, online: nn.Module) -> None:
        """Count a call (``calls``, a buffer, so checkpoints keep the hard update's phase) and
        update the copy from ``online`` (the network it was made from) when due."""
        self.calls.add_(1)
        weights = online.state_dict()
        if self.tau is not None:
            for key, value in self.network.state_dict().items():
                if value.dtype.is_floating_point:
                    value.lerp_(weights[key], self.tau)
        elif int(self.calls) % self.period == 0:
            self.network.load_state_dict(weights)


_TD_TARGETS = ("q_learning", "double", "sarsa")


class TDLoss(LossTerm):
    """Temporal-difference loss for Q: ``E[loss(Q(s, a), y)]`` with ``y`` held constant.

    Targets (``target=``):
    - ``"q_learning"`` (DQN): ``y = r + gamma (1 - terminated) max_a' Q'(s', a')``;
    - ``"double"`` (Double DQN, van Hasselt et al. 2016): ``a* = argmax_a' Q(s', a')`` by the
      online network, ``y = r + gamma (1 - terminated) Q'(s', a*)``;
    - ``"sarsa"``: ``y = r + gamma (1 - terminated) Q'(s', a')`` with the next action actually
      taken, read from ``("next", "action")``.
    ``Q'`` is ``target_network`` (frozen) when given, else the online network without gradient
    (tabular Q-learning and SARSA). ``loss="huber"`` (smooth L1, DQN's) or ``"mse"``; with
    ``"half_mse"``, ``0.5 (Q - y)^2``, one SGD step of size alpha is the tabular update.

    For prioritized replay, each sample's loss is weighted by the batch's ``_weight`` entry
    when it has one (TorchRL's ``PrioritizedSampler`` writes it), and the output holds each
    sample's ``|y - Q|`` as ``sample_td_error`` (the batch is left as it was): the recipe sets it
    as the sample's ``td_error``, the key TorchRL's ``update_tensordict_priority`` reads.
    """

    def __init__(
        self,
        qnet: QValueActor,
        *,
        gamma: float,
        target: str = "q_learning",
        target_network: TargetNetwork | None = None,
        loss: str = "huber",
        name: str = "td",
    ) -> None:
        super().__init__()
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if target not in _TD_TARGETS:
            raise ValueError(f"target must be one of {_TD_TARGETS}, got {target!r}")
        if loss not in REGRESSIONS:
            raise ValueError(f"loss must be one of {', '.join(REGRESSIONS)}, got {loss!r}")
        self.qnet, self.gamma, self.target, self.loss, self.name = qnet, gamma, target, loss, name
        self.target_network = target_network

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        inputs = tuple(self.qnet.in_keys)
        nxt = tuple(("next", key) for key in inputs if isinstance(key, str))
        sarsa = (("next", "action"),) if self.target == "sarsa" else ()
        rewards = (("next", "reward"), ("next", "terminated"))
        return (*inputs, "action", *nxt, *rewards, *sarsa)

    def _action_values(self, network: nn.Module, batch: TensorDictBase) -> torch.Tensor:
        """``network``'s ``action_value`` on a copy of ``batch``'s Q-network inputs."""
        return network(batch.select(*self.qnet.in_keys).copy())["action_value"]

    def forward(self, batch: TensorDictBase) -> TensorDict:
        with torch.enable_grad():
            q = self._action_values(self.qnet, batch)
        action = batch.get("action").long().reshape(q.shape[:-1])
        q_sa = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        nxt = batch.get("next")
        frozen = self.qnet if self.target_network is None else self.target_network
        with torch.no_grad():
            q_next = self._action_values(frozen, nxt)
            if self.target == "q_learning":
                bootstrap = q_next.max(-1).values
            else:
                if self.target == "double":
                    next_action = self._action_values(self.qnet, nxt).argmax(-1)
                else:
                    next_action = nxt.get("action").long().reshape(q_next.shape[:-1])
                bootstrap = q_next.gather(-1, next_action.unsqueeze(-1)).squeeze(-1)
            reward = nxt.get("reward").reshape(q_sa.shape)
            not_terminated = 1.0 - nxt.get("terminated").reshape(q_sa.shape).to(q_sa.dtype)
            y = reward + self.gamma * not_terminated * bootstrap
        value = regression(q_sa, y, self.loss, batch)
        td_error = (y - q_sa).abs().detach()
        return self.output(
            value, td_error=td_error.mean(), q_value=q_sa.mean(), sample_td_error=td_error
        )


# Named compositions: the chapter's objectives, written as the sums they are.
