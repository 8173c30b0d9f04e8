"""Loss terms that compose: every objective of the chapter as a weighted sum of small modules.

A term reads a batch TensorDict and returns a TensorDict with one ``loss_<name>`` scalar and,
where useful, detached diagnostics (``entropy``, ``kl``, ``clip_fraction``, ``td_error``...):
scalars, except per-sample diagnostics named ``sample_*`` (``TDLoss``'s ``sample_td_error``,
which prioritized replay reads), which ``metrics`` leaves out of the log.
Terms combine with ``+``, ``-``, and ``*`` or ``/`` by a number or a ``Schedule`` into a
``LossSum``, whose output holds every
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

from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from torchrl.modules import QValueActor

from .base import (
    REGRESSIONS,
    SAMPLE_WEIGHT,
    WRITERS,
    LossSum,
    LossTerm,
    MissingKeyError,
    Passes,
    Weight,
    metrics,
    regression,
    state_values,
    total,
)
from .policy import (
    ClippedSurrogate,
    Entropy,
    KLPenalty,
    PolicyGradient,
    Surrogate,
    action_log_prob,
    adapt_penalties,
    set_proximal,
)
from .value import Distillation, TargetNetwork, TDLoss, ValueLoss

__all__ = [
    "REGRESSIONS",
    "SAMPLE_WEIGHT",
    "WRITERS",
    "ClippedSurrogate",
    "Distillation",
    "Entropy",
    "KLPenalty",
    "LossSum",
    "LossTerm",
    "MissingKeyError",
    "Passes",
    "PolicyGradient",
    "Surrogate",
    "TDLoss",
    "TargetNetwork",
    "ValueLoss",
    "Weight",
    "a2c",
    "action_log_prob",
    "adapt_penalties",
    "dqn",
    "metrics",
    "ppo_clip",
    "ppo_kl",
    "q_learning",
    "regression",
    "reinforce",
    "reinforce_with_critic",
    "sarsa",
    "set_proximal",
    "state_values",
    "total",
]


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
