"""What every loss term shares: ``LossTerm`` (a module writing one ``loss_<name>`` entry),
``LossSum`` (terms added and weighted), ``Passes`` (the passes of a batch a sum's terms share),
``total`` and ``metrics`` of an output."""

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
    """One term of a loss. Subclasses set ``name`` and implement ``forward(batch)``, which
    returns ``self.output(loss, **diagnostics)``; a term that reads an actor's distribution
    takes ``forward(batch, passes=None)`` and asks ``passes.distribution(actor)``
    (``Passes``), so that inside a ``LossSum`` it shares the pass with the other terms. Terms
    combine with ``+``, ``-``, and ``*`` or ``/`` by a number."""

    name: str = "term"

    def forward(self, batch: TensorDictBase) -> TensorDict:
        raise NotImplementedError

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

    def __mul__(self, weight: float) -> LossSum:
        return LossSum([(float(weight), self)])

    __rmul__ = __mul__

    def __truediv__(self, weight: float) -> LossSum:
        return self * (1.0 / float(weight))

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

    def __truediv__(self, weight: float) -> LossSum:
        return self * (1.0 / float(weight))

    def __neg__(self) -> LossSum:
        return (-1.0) * self

    def __repr__(self) -> str:
        return " + ".join(f"{w:g} * {type(t).__name__}(name={t.name!r})" for w, t in self)
