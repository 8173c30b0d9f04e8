"""What every loss term shares: ``LossTerm`` (a module writing one ``loss_<name>`` entry),
``LossSum`` (terms added and weighted by numbers or schedules), ``Passes`` (the passes of a batch
a sum's terms share), ``regression`` (the weighted regression of the value and TD terms),
``WRITERS`` (which part of the pipeline writes each key a term reads), ``total`` and ``metrics``
of an output."""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from torch import nn

from rlpipe.models import categorical_network, tensor_network
from rlpipe.schedules import Schedule

NestedKey = str | tuple[str, ...]

SAMPLE_WEIGHT = "_weight"
"""The batch entry that weights each sample of a ``regression`` (TorchRL's ``PrioritizedSampler``
writes its importance weights there; the tabular recipes their visit weights)."""

COLLECTED = "the collector (every TorchRL collector and rlpipe's)"
ESTIMATED = "a value estimator (rlpipe.estimators: MonteCarloEstimator, NStepEstimator, td0, gae)"
WRITERS: dict[NestedKey, str] = {
    "observation": COLLECTED,
    "action": COLLECTED,
    ("next", "observation"): COLLECTED,
    ("next", "reward"): COLLECTED,
    ("next", "done"): COLLECTED,
    ("next", "terminated"): COLLECTED,
    ("next", "truncated"): COLLECTED,
    "action_log_prob": "the collector's actor (rlpipe.models.make_policy, whose ProbabilisticActor "
    "returns the log-probability of each action it takes)",
    "logits": "the collector's actor (rlpipe.models.make_policy, categorical)",
    "loc": "the collector's actor (rlpipe.models.make_policy, Gaussian)",
    "scale": "the collector's actor (rlpipe.models.make_policy, Gaussian)",
    "advantage": ESTIMATED,
    "value_target": ESTIMATED,
    "state_value": "TorchRL's estimators (rlpipe.estimators.td0 and gae; NStepEstimator and "
    "MonteCarloEstimator do not write it), or the critic called on the batch",
    ("next", "action"): "a SARSA collection, which keeps the next action taken (rlpipe.td_control)",
    SAMPLE_WEIGHT: "TorchRL's PrioritizedSampler, or a tabular recipe "
    "(rlpipe.tabular.pair_weights)",
}
"""Who writes each key a term may read: the message of a ``MissingKeyError``, and the key
table of docs/losses.md."""


class MissingKeyError(KeyError):
    """A term read a key that nothing wrote into the batch; the message names the key and the
    part of the pipeline that writes it (``WRITERS``)."""

    def __str__(self) -> str:
        return str(self.args[0])


def _key_name(key: NestedKey) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _missing_key_error(term: LossTerm, batch: TensorDictBase) -> MissingKeyError | None:
    """The error naming the first key of ``term.reads`` that ``batch`` lacks (None if it has
    them all)."""
    for key in term.reads:
        if batch.get(key, None) is None:
            writer = WRITERS.get(key, "nothing in rlpipe; the recipe must set it")
            present = ", ".join(sorted(_key_name(k) for k in batch.keys(True, True)))
            return MissingKeyError(
                f"{type(term).__name__}(name={term.name!r}) reads {_key_name(key)!r}, which the "
                f"batch lacks; it is written by {writer} (the batch has: {present})"
            )
    return None


def total(out: TensorDictBase) -> torch.Tensor:
    """The sum of every ``loss_*`` entry of a loss output: what the optimizer minimises."""
    losses = [_tensor(key, value) for key, value in out.items() if str(key).startswith("loss_")]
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
            entries[f"loss/{name[5:]}"] = _tensor(key, value).item()
        else:
            entries[f"train/{name}"] = _tensor(key, value).item()
    return entries


def _tensor(key: Any, value: Any) -> torch.Tensor:
    """``value``, a loss output's entry ``key``, which must be a tensor (a term writes scalars)."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"loss output entry {key!r} is a {type(value).__name__}, not a tensor")
    return value


REGRESSIONS = ("huber", "mse", "half_mse")


def regression(
    prediction: torch.Tensor, target: torch.Tensor, kind: str, batch: TensorDictBase
) -> torch.Tensor:
    """``huber`` / ``mse`` (means) or ``half_mse`` (``0.5 * sum``) of ``prediction - target``,
    each sample weighted by the batch's ``SAMPLE_WEIGHT`` entry when it has one: what a value or
    TD term returns, so that prioritized replay and the tabular recipes' weights reach it.
    ``half_mse``'s gradient step of size alpha on a table is the tabular update
    ``x += alpha (target - x)``."""
    if kind == "huber":
        elementwise = F.smooth_l1_loss(prediction, target, reduction="none")
    else:
        elementwise = F.mse_loss(prediction, target, reduction="none")
    weight = batch.get(SAMPLE_WEIGHT, None)
    if weight is None and kind == "mse":
        return F.mse_loss(prediction, target)
    if weight is not None:
        elementwise = elementwise * weight.detach().reshape(elementwise.shape)
    return 0.5 * elementwise.sum() if kind == "half_mse" else elementwise.mean()


class Passes:
    """The network passes on one batch that several terms of a loss read, computed once:
    ``distribution(actor)``, pi(.|s) under the actor's current parameters.

    ``LossSum`` gives one ``Passes`` to every term that takes it (a ``passes`` argument of
    ``forward``), so A2C's policy gradient and entropy, or PPO's surrogate and entropy, share
    one forward pass and one autograd graph: the gradients of separate passes, at the cost of
    one. A term called on its own gets None and makes its own, with ``Passes.of``::

        def forward(self, batch, passes=None):
            dist = Passes.of(batch, passes).distribution(self.actor)
    """

    def __init__(self, batch: TensorDictBase) -> None:
        self.batch = batch
        self._distributions: dict[int, torch.distributions.Distribution] = {}

    @classmethod
    def of(cls, batch: TensorDictBase, passes: Passes | None) -> Passes:
        """``passes`` (a sum's, which must be of ``batch``), or new ones of ``batch`` when None."""
        if passes is None:
            return cls(batch)
        if passes.batch is not batch:
            raise ValueError("passes were computed on another batch")
        return passes

    def distribution(
        self, actor: ProbabilisticTensorDictSequential
    ) -> torch.distributions.Distribution:
        found = self._distributions.get(id(actor))
        if found is None:
            found = self._distributions[id(actor)] = _current_distribution(actor, self.batch)
        return found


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
        return _FiniteCategorical(net(batch.get(key)))
    return actor.get_dist(batch.select(*actor.in_keys, strict=False).copy())


class _FiniteCategorical(torch.distributions.Categorical):
    """``Categorical`` for a network's logits, which are finite: normalised by one
    ``log_softmax`` (``Categorical`` subtracts a ``logsumexp``, several operations each way),
    ``log_prob`` gathers them without broadcasting against the actions, and ``entropy`` skips
    the clamp that guards against infinite ones. The same values to float32's rounding, with a
    fraction of the operations for autograd to record and run backwards
    (``benchmarks/update.py``)."""

    def __init__(self, logits: torch.Tensor) -> None:
        self.logits = self._param = F.log_softmax(logits, -1)
        self._num_events = logits.size(-1)
        torch.distributions.Distribution.__init__(self, logits.shape[:-1], validate_args=False)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return self.logits.gather(-1, value.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> torch.Tensor:
        return -(self.logits * self.probs).sum(-1)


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
    """One term of a loss: the contract every term keeps (docs/losses.md, "Writing a term").

    - ``name``: the term writes ``loss_<name>`` (logged as ``loss/<name>``);
    - ``forward(batch)`` reads the batch (``[B]`` or ``[envs, time]``), writes nothing into it
      and returns ``self.output(loss, **diagnostics)``;
    - a term that reads an actor's distribution takes ``forward(batch, passes=None)`` and asks
      ``Passes.of(batch, passes).distribution(actor)``, so that inside a ``LossSum`` it shares
      the pass with the other terms;
    - a regression returns ``regression(prediction, target, kind, batch)``, which weights each
      sample by the batch's ``SAMPLE_WEIGHT`` entry when there is one;
    - ``reads``: the batch keys it needs; a key the batch lacks fails as ``MissingKeyError``,
      naming it and what writes it (``WRITERS``).

    Terms combine with ``+``, ``-``, and ``*`` or ``/`` by a number or a ``Schedule``."""

    name: str = "term"

    @property
    def reads(self) -> tuple[NestedKey, ...]:
        """The batch keys ``forward`` reads (what a ``MissingKeyError`` checks)."""
        return ()

    def forward(self, batch: TensorDictBase) -> TensorDict:
        raise NotImplementedError

    def __call__(self, batch: TensorDictBase, *args: Any, **kwargs: Any) -> TensorDict:
        try:
            return super().__call__(batch, *args, **kwargs)
        except Exception as error:
            # tensordict's get returns None for a missing key, so its error may surface later
            # as any kind; it is renamed only where a key the term reads is missing.
            missing = _missing_key_error(self, batch)
            if missing is None or isinstance(error, MissingKeyError):
                raise
            raise missing from error

    def output(self, loss: torch.Tensor, **diagnostics: torch.Tensor) -> TensorDict:
        """What ``forward`` returns: ``loss_<name>`` (the scalar the optimizer minimises) and
        each diagnostic, detached, under its own key (logged as ``train/<key>``)."""
        entries = {f"loss_{self.name}": loss}
        entries.update({key: value.detach() for key, value in diagnostics.items()})
        return TensorDict(entries, batch_size=[])

    def __add__(self, other: LossTerm | LossSum) -> LossSum:
        return LossSum([(1.0, self)]) + other

    def __sub__(self, other: LossTerm | LossSum) -> LossSum:
        return LossSum([(1.0, self)]) - other

    def __mul__(self, weight: Weight) -> LossSum:
        return LossSum([(_weight(weight), self)])

    __rmul__ = __mul__

    def __truediv__(self, weight: float) -> LossSum:
        return self * (1.0 / float(weight))

    def __neg__(self) -> LossSum:
        return LossSum([(-1.0, self)])


Weight = float | Schedule
"""A term's weight in a sum: a number, or a ``Schedule`` of the run's frames or updates."""


def _weight(weight: Weight) -> Weight:
    if isinstance(weight, Schedule):
        return weight
    if isinstance(weight, torch.Tensor) and weight.numel() != 1:
        raise TypeError(f"a term's weight must be a number or a Schedule, got {weight!r}")
    return float(weight)


class LossSum(nn.Module):
    """A weighted sum of terms, behaving like a TorchRL ``LossModule``.

    ``forward(batch)`` returns a TensorDict of each term's weighted ``loss_*`` entry plus all
    diagnostics; ``total(out)`` sums the losses. The terms whose ``forward`` takes ``passes``
    get one ``Passes`` of the batch between them. Two terms with the same ``name`` are an
    error (the second would hide the first in the log).

    A weight may be a ``Schedule`` (``rlpipe.schedules``) of frames or updates: the recipe
    tells the sum where the run is with ``progress(frames=, updates=)`` before each update,
    and the output holds each scheduled weight's value, signed as in the sum, as
    ``weight_<name>`` (logged as ``train/weight_<name>``)::

        entropy_coef = Schedule(0.01, 0.0, length=400_000)  # to 0 over 400k frames
        loss = PolicyGradient(actor) + 0.5 * ValueLoss(critic) - entropy_coef * Entropy(actor)
        loss.progress(frames=trainer.frames)
    """

    def __init__(self, terms: list[tuple[Weight, LossTerm]]) -> None:
        super().__init__()
        names = [term.name for _, term in terms]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ValueError(
                f"terms named {duplicated} appear twice; give one a different name= "
                f"(each term writes loss_<name>)"
            )
        self.weights: list[Weight] = [_weight(weight) for weight, _ in terms]
        self.terms = nn.ModuleList([term for _, term in terms])
        self._shares = ["passes" in inspect.signature(term.forward).parameters for _, term in terms]
        self.frames, self.updates = 0, 0

    def __iter__(self) -> Iterator[tuple[Weight, LossTerm]]:
        return iter(zip(self.weights, self.terms, strict=True))  # type: ignore[arg-type]

    def progress(self, *, frames: int = 0, updates: int = 0) -> LossSum:
        """Where the run is, for the weights that are schedules; ``self``."""
        self.frames, self.updates = frames, updates
        return self

    def forward(self, batch: TensorDictBase) -> TensorDict:
        passes = Passes(batch)
        entries: dict[str, torch.Tensor] = {}
        for weight, term, shares in zip(self.weights, self.terms, self._shares, strict=True):
            if isinstance(weight, Schedule):
                weight = weight(self.frames, self.updates)
                entries[f"weight_{term.name}"] = torch.tensor(weight)
            # A term of weight 0 (PPO's default entropy bonus) is only logged: outside the
            # graph, its backward pass, which would add zeros to the gradients, is not run.
            with torch.no_grad() if weight == 0.0 else contextlib.nullcontext():
                out = term(batch, passes=passes) if shares else term(batch)
            for key, value in out.items():
                name = str(key)
                scaled = name.startswith("loss_") and weight != 1.0
                entries[name] = weight * value if scaled else value
        return TensorDict(entries, batch_size=[])

    def __add__(self, other: LossTerm | LossSum) -> LossSum:
        other_terms = list(other) if isinstance(other, LossSum) else [(1.0, other)]
        return LossSum([*self, *other_terms])

    def __sub__(self, other: LossTerm | LossSum) -> LossSum:
        return self + (-1.0) * other

    def __mul__(self, weight: float) -> LossSum:
        return LossSum([(float(weight) * w, term) for w, term in self])

    __rmul__ = __mul__

    def __truediv__(self, weight: float) -> LossSum:
        return self * (1.0 / float(weight))

    def __neg__(self) -> LossSum:
        return (-1.0) * self

    def __repr__(self) -> str:
        return " + ".join(
            f"{w:g} * {type(t).__name__}(name={t.name!r})"
            if isinstance(w, float)
            else f"({w}) * {type(t).__name__}(name={t.name!r})"
            for w, t in self
        )
