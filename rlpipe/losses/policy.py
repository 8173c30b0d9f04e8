"""The policy terms: the policy gradient, PPO's surrogates and KL penalty, the entropy bonus."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential

from .base import LossSum, LossTerm, NestedKey, Passes, _advantage, _entropy


def _actor_reads(
    actor: ProbabilisticTensorDictSequential, *keys: NestedKey
) -> tuple[NestedKey, ...]:
    return (*actor.in_keys, "action", *keys)


class PolicyGradient(LossTerm):
    """REINFORCE / A2C policy term: ``-E[log pi(a|s) A]`` (Williams 1992; Sutton & Barto 13.3).

    ``A`` is the batch's ``advantage`` (a return, or a return minus a baseline), held constant.
    """

    def __init__(self, actor: ProbabilisticTensorDictSequential, *, name: str = "policy") -> None:
        super().__init__()
        self.actor, self.name = actor, name

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        return _actor_reads(self.actor, "advantage")

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        dist = Passes.of(batch, passes).distribution(self.actor)
        log_prob = dist.log_prob(batch.get("action").detach())
        return self.output(-(log_prob * _advantage(batch, log_prob)).mean())


def _log_prob(
    actor: ProbabilisticTensorDictSequential, batch: TensorDictBase, passes: Passes | None
) -> torch.Tensor:
    """``log pi(a|s)`` of the batch's actions under the actor's current parameters, ``[B]``."""
    return Passes.of(batch, passes).distribution(actor).log_prob(batch.get("action").detach())


def action_log_prob(
    actor: ProbabilisticTensorDictSequential, batch: TensorDictBase
) -> torch.Tensor:
    """``log pi(a|s)`` of the batch's actions under the actor as it is now, without gradient:
    the proximal policy's entry of ``ClippedSurrogate(proximal_key=...)``."""
    with torch.no_grad():
        return _log_prob(actor, batch, None)


def set_proximal(loss: LossSum, batch: TensorDictBase) -> None:
    """Write the entry each decoupled ``ClippedSurrogate`` of ``loss`` reads (its
    ``proximal_key``: ``action_log_prob`` under the actor as it is now) into ``batch``; once per
    policy update, before its epochs. Nothing for a loss without one."""
    for _, term in loss:
        if isinstance(term, ClippedSurrogate) and term.proximal_key is not None:
            batch.set(term.proximal_key, action_log_prob(term.actor, batch))


def _ratio(
    actor: ProbabilisticTensorDictSequential, batch: TensorDictBase, passes: Passes | None
) -> torch.Tensor:
    """``pi(a|s) / pi_old(a|s)`` from the stored behaviour ``action_log_prob``, ``[B]``."""
    log_prob = _log_prob(actor, batch, passes)
    old = batch.get("action_log_prob").detach().reshape(log_prob.shape)
    return (log_prob - old).exp()


class Surrogate(LossTerm):
    """Importance-sampled surrogate: ``-E[ratio A]``, ``ratio = pi(a|s) / pi_old(a|s)`` (TRPO's)."""

    def __init__(self, actor: ProbabilisticTensorDictSequential, *, name: str = "policy") -> None:
        super().__init__()
        self.actor, self.name = actor, name

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        return _actor_reads(self.actor, "action_log_prob", "advantage")

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        ratio = _ratio(self.actor, batch, passes)
        return self.output(-(ratio * _advantage(batch, ratio)).mean(), ratio=ratio.mean())


class ClippedSurrogate(LossTerm):
    """PPO2's clipped surrogate (Schulman et al. 2017, eq. 7):

        -E[min(ratio A, clip(ratio, 1 - epsilon, 1 + epsilon) A)]

    ``epsilon``: roughly how far the new policy may move from the old one per update.

    With ``proximal_key``, the decoupled objective of Hilton et al. 2021 ("Batch size-invariance
    for policy optimization", eq. 3): the ratio is taken to a proximal policy, whose
    log-probabilities of the batch's actions are that entry (the policy at the start of the
    update, ``set_proximal(loss, batch)``), and each sample is weighted by
    ``pi_prox(a|s) / pi_behaviour(a|s)``:

        -E[(pi_prox / pi_behaviour) min(r A, clip(r, 1 - epsilon, 1 + epsilon) A)],
        r = pi(a|s) / pi_prox(a|s)

    so that a batch collected by older weights (a pipelined collector's, part of an update
    behind) is clipped around the weights the update starts from, not around those that
    collected it.
    """

    def __init__(
        self,
        actor: ProbabilisticTensorDictSequential,
        *,
        epsilon: float = 0.2,
        proximal_key: str | None = None,
        name: str = "policy",
    ) -> None:
        super().__init__()
        if not 0.0 < epsilon < 1.0:
            raise ValueError(f"epsilon must be in (0, 1), got {epsilon}")
        self.actor, self.epsilon, self.name = actor, epsilon, name
        self.proximal_key = proximal_key

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        proximal = () if self.proximal_key is None else (self.proximal_key,)
        return _actor_reads(self.actor, "action_log_prob", "advantage", *proximal)

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        if self.proximal_key is None:
            ratio = _ratio(self.actor, batch, passes)
            weight = None
        else:
            log_prob = _log_prob(self.actor, batch, passes)
            proximal = batch.get(self.proximal_key).detach().reshape(log_prob.shape)
            behaviour = batch.get("action_log_prob").detach().reshape(log_prob.shape)
            ratio, weight = (log_prob - proximal).exp(), (proximal - behaviour).exp()
        advantage = _advantage(batch, ratio)
        clipped = ratio.clamp(1.0 - self.epsilon, 1.0 + self.epsilon)
        objective = torch.minimum(ratio * advantage, clipped * advantage)
        clip_fraction = ((ratio - 1.0).abs() > self.epsilon).float().mean()
        if weight is None:
            return self.output(-objective.mean(), clip_fraction=clip_fraction)
        return self.output(
            -(weight * objective).mean(), clip_fraction=clip_fraction, proximal_weight=weight.mean()
        )


class KLPenalty(LossTerm):
    """PPO's adaptive KL penalty (Schulman et al. 2017, section 4): ``beta * E[KL(pi_old || pi)]``.

    ``pi_old`` is rebuilt from the distribution parameters stored in the batch. ``beta`` stays
    fixed within a policy update; ``adapt(batch)``, called once after the update's epochs, is
    the paper's rule on the batch's mean KL ``d`` under the new policy: ``beta *= increase``
    when ``d > 1.5 target_kl``, ``beta *= decrease`` when ``d < target_kl / 1.5``
    (``adaptive=False``: never). ``adapt_penalties(loss, batch)`` adapts every such term of a
    sum.
    """

    beta: torch.Tensor

    def __init__(
        self,
        actor: ProbabilisticTensorDictSequential,
        *,
        beta: float = 1.0,
        target_kl: float = 0.01,
        adaptive: bool = True,
        increase: float = 2.0,
        decrease: float = 0.5,
        name: str = "kl",
    ) -> None:
        super().__init__()
        if beta < 0 or target_kl <= 0 or increase < 1 or not 0 < decrease <= 1:
            raise ValueError(
                f"need beta >= 0, target_kl > 0, increase >= 1, 0 < decrease <= 1; got "
                f"beta={beta}, target_kl={target_kl}, increase={increase}, decrease={decrease}"
            )
        self.actor, self.name = actor, name
        self.target_kl, self.adaptive = target_kl, adaptive
        self.increase, self.decrease = increase, decrease
        self.register_buffer("beta", torch.tensor(float(beta)))

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        return tuple(self.actor.module[-1].in_keys)  # type: ignore[arg-type]

    def _kl(self, batch: TensorDictBase, passes: Passes | None = None) -> torch.Tensor:
        old = self.actor.build_dist_from_params(batch.detach())
        new = Passes.of(batch, passes).distribution(self.actor)
        return torch.distributions.kl_divergence(old, new).mean()

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        kl = self._kl(batch, passes)
        beta = self.beta.clone()
        return self.output(beta * kl, kl=kl, beta=beta)

    def adapt(self, batch: TensorDictBase) -> float:
        """Adapt ``beta`` to the mean KL of ``batch`` under the current policy; return it."""
        with torch.no_grad():
            kl = float(self._kl(batch))
        if self.adaptive:
            if kl > 1.5 * self.target_kl:
                self.beta.mul_(self.increase)
            elif kl < self.target_kl / 1.5:
                self.beta.mul_(self.decrease)
        return kl


def adapt_penalties(loss: LossSum, batch: TensorDictBase) -> dict[str, float]:
    """``adapt(batch)`` every ``KLPenalty`` term of ``loss`` (once per policy update, after its
    epochs); the log entries ``train/<name>_after_update`` (the KL it adapted to) and
    ``train/<name>_beta`` (the new weight)."""
    entries: dict[str, float] = {}
    for _, term in loss:
        if isinstance(term, KLPenalty):
            entries[f"train/{term.name}_after_update"] = term.adapt(batch)
            entries[f"train/{term.name}_beta"] = float(term.beta)
    return entries


class Entropy(LossTerm):
    """The policy's mean entropy ``E[H(pi(.|s))]``; weight it negatively for a bonus (``- c * H``).

    Closed form where the distribution has one, else ``-log pi(a~|s)`` of one reparameterised
    sample.
    """

    def __init__(self, actor: ProbabilisticTensorDictSequential, *, name: str = "entropy") -> None:
        super().__init__()
        self.actor, self.name = actor, name

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        return tuple(self.actor.in_keys)

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        entropy = _entropy(Passes.of(batch, passes).distribution(self.actor)).mean()
        return self.output(entropy, entropy=entropy)
