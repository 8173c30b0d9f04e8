"""Loss terms that compose: every objective of the chapter as a weighted sum of small modules.

A term reads a batch TensorDict and returns a TensorDict with one ``loss_<name>`` scalar and,
where useful, detached diagnostics (``entropy``, ``kl``, ``clip_fraction``, ``td_error``...):
scalars, except per-sample diagnostics named ``sample_*`` (``TDLoss``'s ``sample_td_error``,
which prioritized replay reads), which ``metrics`` leaves out of the log.
Terms combine with ``+``, ``-`` and scalar ``*`` into a ``LossSum``, whose output holds every
weighted ``loss_*`` entry and every diagnostic; ``total(out)``, the sum of the ``loss_*``
entries, is what the optimizer minimises:

    a2c = PolicyGradient(actor) + 0.5 * ValueLoss(critic) - 0.01 * Entropy(actor)
    out = a2c(batch)            # loss_policy, loss_value, loss_entropy, entropy
    total(out).backward()

Keys read (TorchRL's): ``action``, ``action_log_prob`` (the behaviour policy's, for ratios),
``advantage`` and ``value_target`` (from ``rlpipe.estimators``), ``("next", ...)`` for TD terms,
and the distribution parameters the actor stored while collecting (``logits`` or ``loc``/``scale``)
for the KL penalty.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from torch import nn
from torchrl.modules import QValueActor

from rlpipe.exploration import RND
from rlpipe.models import categorical_network, tensor_network


def total(out: TensorDictBase) -> torch.Tensor:
    """The sum of every ``loss_*`` entry of a loss output: what the optimizer minimises."""
    losses = [value for key, value in out.items() if str(key).startswith("loss_")]
    if not losses:
        raise ValueError(f"no loss_* entry in {list(out.keys())}")
    return torch.stack(losses).sum()


def metrics(out: TensorDictBase) -> dict[str, float]:
    """A loss output as log entries: ``loss_<name>`` as ``loss/<name>``, diagnostics as
    ``train/<name>``."""
    entries = {}
    for key, value in out.items():
        name = str(key)
        if name.startswith("sample_"):
            continue
        if name.startswith("loss_"):
            entries[f"loss/{name[5:]}"] = value.item()
        else:
            entries[f"train/{name}"] = value.item()
    return entries


def _regression(
    prediction: torch.Tensor, target: torch.Tensor, kind: str, batch: TensorDictBase
) -> torch.Tensor:
    """``huber`` / ``mse`` (means) or ``half_mse`` (``0.5 * sum``) of ``prediction - target``,
    each sample weighted by the batch's ``_weight`` entry when it has one."""
    if kind == "huber":
        elementwise = F.smooth_l1_loss(prediction, target, reduction="none")
    else:
        elementwise = F.mse_loss(prediction, target, reduction="none")
    weight = batch.get("_weight", None)
    if weight is not None:
        elementwise = elementwise * weight.detach().reshape(elementwise.shape)
    return 0.5 * elementwise.sum() if kind == "half_mse" else elementwise.mean()


class Passes:
    """The network passes on one batch that several terms of a loss read, computed once:
    ``distribution(actor)``, pi(.|s) under the actor's current parameters.

    ``LossSum`` gives one ``Passes`` to every term that takes it (a ``passes`` argument of
    ``forward``), so A2C's policy gradient and entropy, or PPO's surrogate and entropy, share
    one forward pass and one autograd graph: the gradients of separate passes, at the cost of
    one. A term called on its own makes its own.
    """

    def __init__(self, batch: TensorDictBase) -> None:
        self.batch = batch
        self._distributions: dict[int, torch.distributions.Distribution] = {}

    def distribution(
        self, actor: ProbabilisticTensorDictSequential
    ) -> torch.distributions.Distribution:
        found = self._distributions.get(id(actor))
        if found is None:
            found = self._distributions[id(actor)] = _current_distribution(actor, self.batch)
        return found


def _passes(batch: TensorDictBase, passes: Passes | None) -> Passes:
    if passes is None:
        return Passes(batch)
    if passes.batch is not batch:
        raise ValueError("passes were computed on another batch")
    return passes


def _current_distribution(
    actor: ProbabilisticTensorDictSequential, batch: TensorDictBase
) -> torch.distributions.Distribution:
    """``actor.get_dist`` on the batch's inputs; for a categorical ``make_policy`` actor, the
    same ``Categorical(logits=net(observation))`` built on the tensor directly (cheaper than
    the TensorDict path on A3C's small batches), without argument checks: the logits are the
    network's and the actions the batch's, and the checks (finite logits at construction,
    actions in range at ``log_prob``) would cost more than the loss itself."""
    network = categorical_network(actor)
    if network is not None:
        net, key = network
        return torch.distributions.Categorical(logits=net(batch.get(key)), validate_args=False)
    return actor.get_dist(batch.select(*actor.in_keys, strict=False).copy())


def state_values(critic: TensorDictModuleBase, batch: TensorDictBase) -> torch.Tensor:
    """V(s) of the critic on the batch's inputs, ``[..., 1]``, without writing into ``batch``;
    on the tensor directly for a ``make_critic`` critic."""
    network = tensor_network(critic)
    if network is not None:
        net, key = network
        return net(batch.get(key))
    return critic(batch.select(*critic.in_keys).copy())["state_value"]


def _entropy(dist: torch.distributions.Distribution) -> torch.Tensor:
    try:
        return dist.entropy()
    except NotImplementedError:
        sample = dist.rsample()
        return -dist.log_prob(sample)


def _advantage(batch: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
    return batch.get("advantage").detach().reshape(like.shape)


class LossTerm(nn.Module):
    """One term of a loss. Subclasses set ``name`` and implement ``forward(batch)``; a term
    that reads an actor's distribution takes ``forward(batch, passes=None)`` and asks
    ``passes.distribution(actor)`` (``Passes``), so that inside a ``LossSum`` it shares the
    pass with the other terms."""

    name: str = "term"

    def forward(self, batch: TensorDictBase) -> TensorDict:
        raise NotImplementedError

    def _out(self, loss: torch.Tensor, **diagnostics: torch.Tensor) -> TensorDict:
        entries = {f"loss_{self.name}": loss}
        entries.update({key: value.detach() for key, value in diagnostics.items()})
        return TensorDict(entries, batch_size=[])

    def __add__(self, other: LossTerm | LossSum) -> LossSum:
        return LossSum([(1.0, self)]) + other

    def __sub__(self, other: LossTerm | LossSum) -> LossSum:
        return LossSum([(1.0, self)]) - other

    def __mul__(self, weight: float) -> LossSum:
        return LossSum([(float(weight), self)])

    __rmul__ = __mul__

    def __neg__(self) -> LossSum:
        return LossSum([(-1.0, self)])


class LossSum(nn.Module):
    """A weighted sum of terms, behaving like a TorchRL ``LossModule``.

    ``forward(batch)`` returns a TensorDict of each term's weighted ``loss_*`` entry plus all
    diagnostics; ``total(out)`` sums the losses. The terms whose ``forward`` takes ``passes``
    get one ``Passes`` of the batch between them. Two terms with the same ``name`` are an
    error (the second would hide the first in the log).
    """

    def __init__(self, terms: list[tuple[float, LossTerm]]) -> None:
        super().__init__()
        names = [term.name for _, term in terms]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ValueError(
                f"terms named {duplicated} appear twice; give one a different name= "
                f"(each term writes loss_<name>)"
            )
        self.weights = [weight for weight, _ in terms]
        self.terms = nn.ModuleList([term for _, term in terms])
        self._shares = ["passes" in inspect.signature(term.forward).parameters for _, term in terms]

    def __iter__(self) -> Iterator[tuple[float, LossTerm]]:
        return iter(zip(self.weights, self.terms, strict=True))  # type: ignore[arg-type]

    def forward(self, batch: TensorDictBase) -> TensorDict:
        passes = Passes(batch)
        entries: dict[str, torch.Tensor] = {}
        for weight, term, shares in zip(self.weights, self.terms, self._shares, strict=True):
            # A term of weight 0 (PPO's default entropy bonus) is only logged: outside the
            # graph, its backward pass, which would add zeros to the gradients, is not run.
            with torch.no_grad() if weight == 0.0 else contextlib.nullcontext():
                out = term(batch, passes=passes) if shares else term(batch)
            for key, value in out.items():
                name = str(key)
                entries[name] = weight * value if name.startswith("loss_") else value
        return TensorDict(entries, batch_size=[])

    def __add__(self, other: LossTerm | LossSum) -> LossSum:
        other_terms = list(other) if isinstance(other, LossSum) else [(1.0, other)]
        return LossSum([*self, *other_terms])

    def __sub__(self, other: LossTerm | LossSum) -> LossSum:
        return self + (-1.0) * other

    def __mul__(self, weight: float) -> LossSum:
        return LossSum([(float(weight) * w, term) for w, term in self])

    __rmul__ = __mul__

    def __neg__(self) -> LossSum:
        return (-1.0) * self

    def __repr__(self) -> str:
        return " + ".join(f"{w:g} * {type(t).__name__}(name={t.name!r})" for w, t in self)


class PolicyGradient(LossTerm):
    """REINFORCE / A2C policy term: ``-E[log pi(a|s) A]`` (Williams 1992; Sutton & Barto 13.3).

    ``A`` is the batch's ``advantage`` (a return, or a return minus a baseline), held constant.
    """

    def __init__(self, actor: ProbabilisticTensorDictSequential, *, name: str = "policy") -> None:
        super().__init__()
        self.actor, self.name = actor, name

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        dist = _passes(batch, passes).distribution(self.actor)
        log_prob = dist.log_prob(batch.get("action").detach())
        return self._out(-(log_prob * _advantage(batch, log_prob)).mean())


def _log_prob(
    actor: ProbabilisticTensorDictSequential, batch: TensorDictBase, passes: Passes | None
) -> torch.Tensor:
    """``log pi(a|s)`` of the batch's actions under the actor's current parameters, ``[B]``."""
    return _passes(batch, passes).distribution(actor).log_prob(batch.get("action").detach())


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

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        ratio = _ratio(self.actor, batch, passes)
        return self._out(-(ratio * _advantage(batch, ratio)).mean(), ratio=ratio.mean())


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
            return self._out(-objective.mean(), clip_fraction=clip_fraction)
        return self._out(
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

    def _kl(self, batch: TensorDictBase, passes: Passes | None = None) -> torch.Tensor:
        old = self.actor.build_dist_from_params(batch.detach())
        new = _passes(batch, passes).distribution(self.actor)
        return torch.distributions.kl_divergence(old, new).mean()

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        kl = self._kl(batch, passes)
        beta = self.beta.clone()
        return self._out(beta * kl, kl=kl, beta=beta)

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

    def forward(self, batch: TensorDictBase, passes: Passes | None = None) -> TensorDict:
        entropy = _entropy(_passes(batch, passes).distribution(self.actor)).mean()
        return self._out(entropy, entropy=entropy)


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
        if loss not in ("mse", "huber", "half_mse"):
            raise ValueError(f"loss must be 'mse', 'huber' or 'half_mse', got {loss!r}")
        self.critic, self.loss, self.name, self.target_key = critic, loss, name, target_key

    def forward(self, batch: TensorDictBase) -> TensorDict:
        value = state_values(self.critic, batch)
        target = batch.get(self.target_key).detach().reshape(value.shape)
        return self._out(_regression(value, target, self.loss, batch), value=value.mean())


class Distillation(LossTerm):
    """Random network distillation's predictor regression (Burda et al. 2018): the mean over
    the batch of ``rnd.error(s')``, the predictor's squared error against the fixed random
    target on each step's next observation. Its gradient reaches the predictor only; added to
    a policy's loss it trains the novelty model the intrinsic reward reads
    (``rlpipe.exploration.RND``)."""

    def __init__(self, rnd: RND, *, name: str = "rnd") -> None:
        super().__init__()
        self.rnd, self.name = rnd, name

    def forward(self, batch: TensorDictBase) -> TensorDict:
        error = self.rnd.error(batch.get(("next", self.rnd.key)))
        return self._out(error.mean())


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
        if loss not in ("huber", "mse", "half_mse"):
            raise ValueError(f"loss must be 'huber', 'mse' or 'half_mse', got {loss!r}")
        self.qnet, self.gamma, self.target, self.loss, self.name = qnet, gamma, target, loss, name
        self.target_network = target_network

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
        value = _regression(q_sa, y, self.loss, batch)
        td_error = (y - q_sa).abs().detach()
        return self._out(
            value, td_error=td_error.mean(), q_value=q_sa.mean(), sample_td_error=td_error
        )


# Named compositions: the chapter's objectives, written as the sums they are.


def reinforce(actor: ProbabilisticTensorDictSequential) -> LossSum:
    """REINFORCE: the policy gradient alone; the baseline lives in the estimator's advantage."""
    return 1.0 * PolicyGradient(actor)


def reinforce_with_critic(
    actor: ProbabilisticTensorDictSequential,
    critic: TensorDictModuleBase,
    *,
    value_coef: float = 0.5,
) -> LossSum:
    """REINFORCE with a learned baseline: the policy gradient plus the critic's regression."""
    return PolicyGradient(actor) + value_coef * ValueLoss(critic)


def a2c(
    actor: ProbabilisticTensorDictSequential,
    critic: TensorDictModuleBase,
    *,
    value_coef: float = 0.5,
    entropy_coef: float = 0.01,
) -> LossSum:
    """A2C / A3C (Mnih et al. 2016): ``PolicyGradient + c_v ValueLoss - c_H Entropy``."""
    return PolicyGradient(actor) + value_coef * ValueLoss(critic) - entropy_coef * Entropy(actor)


def ppo_clip(
    actor: ProbabilisticTensorDictSequential,
    critic: TensorDictModuleBase,
    *,
    epsilon: float = 0.2,
    value_coef: float = 0.5,
    entropy_coef: float = 0.01,
    proximal_key: str | None = None,
) -> LossSum:
    """PPO-clip: ``ClippedSurrogate + c_v ValueLoss - c_H Entropy`` (Schulman et al. 2017, eq 9);
    ``proximal_key``: the decoupled surrogate (``ClippedSurrogate``)."""
    return (
        ClippedSurrogate(actor, epsilon=epsilon, proximal_key=proximal_key)
        + value_coef * ValueLoss(critic)
        - entropy_coef * Entropy(actor)
    )


def ppo_kl(
    actor: ProbabilisticTensorDictSequential,
    critic: TensorDictModuleBase,
    *,
    beta: float = 1.0,
    target_kl: float = 0.01,
    value_coef: float = 0.5,
    entropy_coef: float = 0.01,
) -> LossSum:
    """PPO with the adaptive KL penalty: ``Surrogate + KLPenalty + c_v ValueLoss - c_H Entropy``."""
    return (
        Surrogate(actor)
        + KLPenalty(actor, beta=beta, target_kl=target_kl)
        + value_coef * ValueLoss(critic)
        - entropy_coef * Entropy(actor)
    )


def dqn(
    qnet: QValueActor,
    target_network: TargetNetwork,
    *,
    gamma: float,
    double: bool = False,
    loss: str = "huber",
) -> LossSum:
    """DQN (Mnih et al. 2015) with a frozen target network; ``double=True`` for Double DQN.

    Dueling is a model choice (``rlpipe.models.make_q_network(dueling=True)``), not a loss.
    """
    target = "double" if double else "q_learning"
    return 1.0 * TDLoss(qnet, gamma=gamma, target=target, target_network=target_network, loss=loss)


def q_learning(qnet: QValueActor, *, gamma: float) -> LossSum:
    """Tabular Q-learning: ``0.5 (Q(s,a) - (r + gamma max_a' Q(s',a')))^2``, batch-summed."""
    return 1.0 * TDLoss(qnet, gamma=gamma, target="q_learning", loss="half_mse")


def sarsa(qnet: QValueActor, *, gamma: float) -> LossSum:
    """Tabular SARSA: as Q-learning, with the next action actually taken."""
    return 1.0 * TDLoss(qnet, gamma=gamma, target="sarsa", loss="half_mse")
