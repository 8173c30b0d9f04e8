"""Networks built from an environment's specs.

Every builder reads the observation size from ``observation_spec["observation"]`` and the action
space from ``action_spec_unbatched``, so one call serves the maze, the cart-poles and CartPole-v1.
Keys follow TorchRL: policies write ``action``, ``action_log_prob`` and their distribution's
parameters (``logits``, or ``loc`` and ``scale``); critics ``state_value``; Q-networks
``action_value`` and the greedy ``action``.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence
from typing import Any, Literal, get_args

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded, Categorical
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import (
    MLP,
    IndependentNormal,
    ProbabilisticActor,
    QValueActor,
    TanhNormal,
    ValueOperator,
)

Hidden = Sequence[int]
Init = Literal["default", "orthogonal"]
INITS: tuple[str, ...] = get_args(Init)


def observation_size(env: EnvBase) -> int:
    """Length of the env's float ``observation`` vector."""
    return int(env.observation_spec["observation"].shape[-1])


def is_discrete(env: EnvBase) -> bool:
    """Whether the env's action is a categorical index (maze, CartPole-v1, discrete cart-pole)."""
    return isinstance(env.action_spec_unbatched, Categorical)


def num_actions(env: EnvBase) -> int:
    """Number of discrete actions; a ValueError naming the action spec if it is continuous."""
    spec = env.action_spec_unbatched
    if not isinstance(spec, Categorical):
        raise ValueError(
            f"this model needs discrete actions, but the env's action is {type(spec).__name__} "
            f"{tuple(spec.shape)}; for the cart-pole tasks pass discrete_actions=K to make_env"
        )
    return int(spec.n)


def mlp(in_features: int, out_features: int, hidden: Hidden) -> MLP:
    """The tanh MLP every network here is built on: ``hidden`` widths, a linear output."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden),
        activation_class=nn.Tanh,
    )


def orthogonal_init(module: nn.Module, *, last_gain: float) -> nn.Module:
    """Re-initialise ``module``'s linear layers: orthogonal weights of gain sqrt(2), the last
    layer's of ``last_gain``, and zero biases (the PPO implementations' initialisation,
    Andrychowicz et al. 2021: a policy head of gain 0.01 starts near uniform)."""
    layers = [layer for layer in module.modules() if isinstance(layer, nn.Linear)]
    for i, layer in enumerate(layers):
        gain = last_gain if i == len(layers) - 1 else math.sqrt(2)
        nn.init.orthogonal_(layer.weight, gain=gain)
        nn.init.zeros_(layer.bias)
    return module


def _initialised(module: nn.Module, init: str, last_gain: float) -> nn.Module:
    if init == "orthogonal":
        return orthogonal_init(module, last_gain=last_gain)
    if init != "default":
        raise ValueError(f"init must be one of {', '.join(INITS)}, got {init!r}")
    return module


def _policy_head(
    env: EnvBase, module: nn.Module, in_key: str, continuous: str
) -> ProbabilisticActor:
    spec = env.action_spec_unbatched
    if isinstance(spec, Categorical):
        return ProbabilisticActor(
            TensorDictModule(module, in_keys=[in_key], out_keys=["logits"]),
            in_keys=["logits"],
            distribution_class=torch.distributions.Categorical,
            spec=spec,
            return_log_prob=True,
        )
    if not isinstance(spec, Bounded):
        raise ValueError(
            f"unsupported action spec {type(spec).__name__}; expected Categorical or Bounded"
        )
    params = TensorDictModule(
        nn.Sequential(module, NormalParamExtractor()), in_keys=[in_key], out_keys=["loc", "scale"]
    )
    if continuous == "tanh_normal":
        return ProbabilisticActor(
            params,
            in_keys=["loc", "scale"],
            distribution_class=TanhNormal,
            distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
            spec=spec,
            return_log_prob=True,
        )
    if continuous == "normal":
        return ProbabilisticActor(
            params,
            in_keys=["loc", "scale"],
            distribution_class=IndependentNormal,
            spec=spec,
            return_log_prob=True,
        )
    raise ValueError(f"continuous must be 'tanh_normal' or 'normal', got {continuous!r}")


def make_policy(
    env: EnvBase,
    *,
    hidden: Hidden = (64, 64),
    continuous: str = "tanh_normal",
    init: Init = "default",
) -> ProbabilisticActor:
    """A stochastic policy pi(a|s): categorical over discrete actions, else a (tanh-)normal.

    ``continuous="tanh_normal"`` squashes a normal into the action bounds; ``"normal"`` leaves it
    unsquashed (closed-form entropy and KL, as the PPO/A2C equivalence tests use).
    ``init="orthogonal"``: ``orthogonal_init`` with a last layer of gain 0.01; ``"default"``:
    PyTorch's.
    """
    spec = env.action_spec_unbatched
    out = int(spec.n) if isinstance(spec, Categorical) else 2 * int(spec.shape[-1])
    net = _initialised(mlp(observation_size(env), out, hidden), init, 0.01)
    return _policy_head(env, net, "observation", continuous)


class PlainMLP:
    """``net``'s forward as plain torch calls, where ``net`` is a stack of ``nn.Linear`` and
    ``nn.Tanh`` layers (every ``make_policy`` and ``make_critic`` network): the same operations
    on the same parameters, without ``nn.Module.__call__`` around each layer, whose hooks and
    checks cost as much as the layer itself on A3C's small batches (``benchmarks/update.py``).
    It reads the parameters from ``net``'s layers at each call, so it follows
    ``load_state_dict``, ``to``, ``share_memory`` and a parameter replaced."""

    def __init__(self, net: nn.Sequential) -> None:
        self.layers = tuple(net)
        self._layers: list[dict[str, Any] | None] = [
            layer._parameters if type(layer) is nn.Linear else None for layer in self.layers
        ]

    @staticmethod
    def applies(net: nn.Module) -> bool:
        if type(net) not in (nn.Sequential, MLP) or getattr(net, "_reshape_out", False):
            return False
        return all(type(layer) in (nn.Linear, nn.Tanh) for layer in net.children())

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        for linear in self._layers:
            x = x.tanh() if linear is None else F.linear(x, linear["weight"], linear["bias"])
        return x


Network = Callable[[torch.Tensor], torch.Tensor]


def tensor_network(module: TensorDictModuleBase) -> tuple[Network, str] | None:
    """The network inside ``module`` (as a ``PlainMLP`` where it is one) and the key it reads,
    where ``module`` only calls that network on one entry and writes one (a ``make_critic``
    critic; a categorical ``make_policy`` actor's logits head): calling it on the tensor gives
    what the module writes, with no TensorDict built. None for any other module."""
    if type(module) not in (TensorDictModule, ValueOperator):
        return None
    assert isinstance(module, TensorDictModule)
    if len(module.in_keys) != 1 or len(module.out_keys) != 1:
        return None
    key = module.in_keys[0]
    if not isinstance(key, str):
        return None
    net = module.module
    if isinstance(net, nn.Sequential) and PlainMLP.applies(net):
        cached = _PLAIN.get(net)
        if cached is None or cached.layers != tuple(net):
            cached = _PLAIN[net] = PlainMLP(net)
        return cached, key
    return net, key


_PLAIN: weakref.WeakKeyDictionary[nn.Module, PlainMLP] = weakref.WeakKeyDictionary()
"""Each network's ``PlainMLP``, built once (the losses and estimators ask every update); a
network whose layers were replaced gets a new one."""


def categorical_network(actor: TensorDictModuleBase) -> tuple[Network, str] | None:
    """``tensor_network`` of a categorical ``make_policy`` actor's head (the network that
    writes its ``logits``); None for any other actor."""
    if not isinstance(actor, ProbabilisticActor) or actor.out_keys[-1] != "action_log_prob":
        return None
    if actor.module[-1].distribution_class is not torch.distributions.Categorical:
        return None
    head = actor.module[0]
    return tensor_network(head) if list(head.out_keys) == ["logits"] else None


class CategoricalSampler(TensorDictModuleBase):
    """What a categorical ``make_policy`` actor writes (``logits``, ``action``,
    ``action_log_prob``), computed directly from its network: several times cheaper per call
    than the ``ProbabilisticActor`` path, which matters when a collector calls it every step.

    It shares the actor's parameters; samples under exploration, takes the argmax under
    ``ExplorationType.DETERMINISTIC`` (the distribution's mode, as the actor does). Losses keep
    using the actor itself (``get_dist``).
    """

    def __init__(self, actor: ProbabilisticActor) -> None:
        super().__init__()
        network = categorical_network(actor)
        if network is None:
            raise ValueError("CategoricalSampler needs a categorical make_policy actor")
        self.net, key = network
        self.actor = actor
        self.in_keys = [key]
        self.out_keys = ["logits", "action", "action_log_prob"]

    def act(self, observation: torch.Tensor) -> dict[str, torch.Tensor]:
        """The out_keys' values for an ``observation`` tensor, on plain tensors. A sample is the
        inverse of the distribution's CDF at one uniform draw per row: the same distribution
        as ``torch.multinomial``'s, in less time on a small batch."""
        logits = self.net(observation)
        log_probs = F.log_softmax(logits, -1)
        if exploration_type() == ExplorationType.DETERMINISTIC:
            action = logits.argmax(-1)
        else:
            cdf = log_probs.exp().cumsum(-1)[..., :-1]
            action = (cdf < torch.rand((*cdf.shape[:-1], 1), device=cdf.device)).sum(-1)
        log_prob = log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return {"logits": logits, "action": action, "action_log_prob": log_prob}

    def greedy(self, observation: torch.Tensor) -> torch.Tensor:
        """The deterministic action alone (the logits' argmax)."""
        return self.net(observation).argmax(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in self.act(tensordict.get(self.in_keys[0])).items():
            tensordict.set(key, value)
        return tensordict


def fast_policy(actor: ProbabilisticActor) -> TensorDictModuleBase:
    """The cheapest module that acts as ``actor`` does: ``CategoricalSampler`` for a categorical
    policy, the actor itself otherwise."""
    if categorical_network(actor) is not None:
        return CategoricalSampler(actor)
    return actor


def make_critic(
    env: EnvBase, *, hidden: Hidden = (64, 64), init: Init = "default"
) -> ValueOperator:
    """A state-value critic V(s), writing ``state_value`` (``[..., 1]``); ``init="orthogonal"``:
    ``orthogonal_init`` with a last layer of gain 1."""
    net = _initialised(mlp(observation_size(env), 1, hidden), init, 1.0)
    return ValueOperator(net, in_keys=["observation"])


class DuelingHead(nn.Module):
    """Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a') (Wang et al. 2016, eq. 9) on a shared MLP."""

    def __init__(self, in_features: int, n_actions: int, hidden: Hidden) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("a dueling network needs at least one hidden layer")
        self.trunk = nn.Sequential(mlp(in_features, hidden[-1], hidden[:-1]), nn.Tanh())
        self.value = nn.Linear(hidden[-1], 1)
        self.advantage = nn.Linear(hidden[-1], n_actions)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        features = self.trunk(observation)
        advantage = self.advantage(features)
        return self.value(features) + advantage - advantage.mean(-1, keepdim=True)


def make_q_network(
    env: EnvBase, *, hidden: Hidden = (64, 64), dueling: bool = False
) -> QValueActor:
    """Q(s, .) over the env's discrete actions, greedy ``action``; ``dueling`` splits V and A."""
    n, size = num_actions(env), observation_size(env)
    net = DuelingHead(size, n, hidden) if dueling else mlp(size, n, hidden)
    return QValueActor(net, in_keys=["observation"], spec=env.action_spec_unbatched)


def make_q_table(env: EnvBase) -> QValueActor:
    """A tabular Q(s, a): a bias-free linear map of the one-hot observation, initialised to 0.

    With one-hot inputs, ``weight[a, s]`` *is* Q(s, a), and an SGD step of size alpha on
    ``0.5 (Q(s, a) - target)^2`` is exactly the tabular update ``Q(s,a) += alpha (target - Q)``.
    """
    table = nn.Linear(observation_size(env), num_actions(env), bias=False)
    nn.init.zeros_(table.weight)
    return QValueActor(table, in_keys=["observation"], spec=env.action_spec_unbatched)


class ActorCritic(nn.Module):
    """The global network: an actor, a critic, and the update count their weights come from."""

    version: torch.Tensor

    def __init__(self, env: EnvBase, hidden: Hidden, init: Init = "default") -> None:
        super().__init__()
        self.actor = make_policy(env, hidden=hidden, init=init)
        self.critic = make_critic(env, hidden=hidden, init=init)
        self.register_buffer("version", torch.zeros((), dtype=torch.int64))


class VersionedPolicy(TensorDictModuleBase):
    """The actor, writing the version of its weights into every step as ``policy_version``.

    It acts through ``fast_policy(model.actor)`` (the actor's parameters, a cheaper call per
    step), and its module tree is that policy and ``version`` (``model.version`` itself, a
    buffer shared with the model), so the weights a collector sends to its workers are the
    actor's and the version, not the critic's. The version is read before acting: workers'
    weights live in shared memory and can change during a step, so the tag is the oldest
    version the action may come from.
    """

    version: torch.Tensor

    def __init__(self, model: ActorCritic) -> None:
        super().__init__()
        self.act = fast_policy(model.actor)
        self.register_buffer("version", model.version)
        self.in_keys = list(model.actor.in_keys)
        self.out_keys = [*model.actor.out_keys, "policy_version"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        version = self.version.expand(tensordict.batch_size).clone()
        self.act(tensordict)
        tensordict.set("policy_version", version)
        return tensordict

    @staticmethod
    def staleness(batch: TensorDictBase, updates: int) -> dict[str, float]:
        """How many updates behind ``updates`` the weights that acted in ``batch`` were, on
        average (``train/staleness``), and their mean version."""
        version = batch["policy_version"].double().mean().item()
        return {"train/staleness": updates - version, "train/batch_policy_version": version}
