"""Composed losses against TorchRL's monolithic ones: same values, same gradients (1e-6).

Settings shared by both sides are stated in each test; advantages and value targets are given
in the batch, so no value estimator runs inside TorchRL's losses.
"""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import A2CLoss, ClipPPOLoss, DQNLoss, KLPENPPOLoss

import envs
from rlpipe import losses
from rlpipe.models import make_critic, make_policy, make_q_network

B = 16


@pytest.fixture(params=["CartPole-v1", "cartpole-balance"], ids=["categorical", "normal"])
def actor_critic_batch(request):
    """Policy (categorical, or an untanhed normal for closed-form entropy and KL), critic, batch."""
    torch.manual_seed(0)
    env = envs.make_env(request.param)
    actor = make_policy(env, hidden=(16,), continuous="normal")
    critic = make_critic(env, hidden=(16,))
    size = env.observation_spec["observation"].shape[-1]
    batch = TensorDict({"observation": torch.randn(B, size)}, batch_size=[B])
    with torch.no_grad():
        actor(batch)
    batch["action_log_prob"] = batch["action_log_prob"] + 0.3 * torch.randn(B)
    for key in ("logits", "loc"):
        if key in batch.keys():  # noqa: SIM118 (TensorDict has no __contains__)
            batch[key] = batch[key] + 0.2 * torch.randn_like(batch[key])
    batch["advantage"] = torch.randn(B, 1)
    batch["value_target"] = torch.randn(B, 1)
    return actor, critic, batch


def _grads(loss, modules):
    params = [p for m in modules for p in m.parameters()]
    return torch.autograd.grad(loss, params, allow_unused=False)


ACTOR_CRITIC_PAIRS = [
    ("loss_policy", "loss_objective"),
    ("loss_value", "loss_critic"),
    ("loss_entropy", "loss_entropy"),
]
"""Our loss entries and the TorchRL entries they must equal."""


def _compare(ours, theirs, pairs, modules):
    for our_key, their_key in pairs:
        assert ours[our_key].item() == pytest.approx(theirs[their_key].item(), abs=1e-6), our_key
    our_total = losses.total(ours)
    their_total = sum(v for k, v in theirs.items() if k == "loss" or k.startswith("loss_"))
    assert our_total.item() == pytest.approx(their_total.item(), abs=1e-6)
    for g_ours, g_theirs in zip(
        _grads(our_total, modules), _grads(their_total, modules), strict=True
    ):
        torch.testing.assert_close(g_ours, g_theirs, atol=1e-6, rtol=0)


def test_a2c_matches_torchrl(actor_critic_batch):
    """A2CLoss(entropy_coeff=0.01, critic_coeff=0.5, loss_critic_type="l2")."""
    actor, critic, batch = actor_critic_batch
    ours = losses.a2c(actor, critic, value_coef=0.5, entropy_coef=0.01)(batch.clone())
    reference = A2CLoss(
        actor,
        critic,
        entropy_coeff=0.01,
        critic_coeff=0.5,
        loss_critic_type="l2",
        functional=False,
    )
    theirs = reference(batch.clone())
    _compare(ours, theirs, ACTOR_CRITIC_PAIRS, [actor, critic])


def test_ppo_clip_matches_torchrl(actor_critic_batch):
    """ClipPPOLoss(clip_epsilon=0.2, entropy_coeff=0.01, critic_coeff=0.5, l2, no normalisation)."""
    actor, critic, batch = actor_critic_batch
    ours = losses.ppo_clip(actor, critic, epsilon=0.2, value_coef=0.5, entropy_coef=0.01)(
        batch.clone()
    )
    reference = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=0.2,
        entropy_coeff=0.01,
        critic_coeff=0.5,
        loss_critic_type="l2",
        normalize_advantage=False,
        functional=False,
    )
    theirs = reference(batch.clone())
    _compare(ours, theirs, ACTOR_CRITIC_PAIRS, [actor, critic])
    assert 0.0 < ours["clip_fraction"].item() < 1.0


def _kl_losses(actor, critic, adaptive):
    """PPO-KL both ways: dtarg=0.01, beta=1.0, entropy 0.01, critic 0.5 (l2); TorchRL's beta is
    held fixed by increment = decrement = 1 unless ``adaptive``."""
    ours = losses.ppo_kl(actor, critic, beta=1.0, target_kl=0.01, value_coef=0.5, entropy_coef=0.01)
    factor = (2.0, 0.5) if adaptive else (1.0, 1.0)
    reference = KLPENPPOLoss(
        actor,
        critic,
        dtarg=0.01,
        beta=1.0,
        increment=factor[0],
        decrement=factor[1],
        entropy_coeff=0.01,
        critic_coeff=0.5,
        loss_critic_type="l2",
        normalize_advantage=False,
        functional=False,
    )
    return ours, reference


def _merge_penalty(out):
    """TorchRL folds the KL penalty into loss_objective; here it is a term of its own."""
    merged = out.clone()
    merged["loss_policy"] = out["loss_policy"] + out["loss_kl"]
    del merged["loss_kl"]
    return merged


def test_ppo_kl_matches_torchrl(actor_critic_batch):
    actor, critic, batch = actor_critic_batch
    ours_loss, reference = _kl_losses(actor, critic, adaptive=False)
    ours = ours_loss(batch.clone())
    theirs = reference(batch.clone())
    _compare(_merge_penalty(ours), theirs, ACTOR_CRITIC_PAIRS, [actor, critic])
    assert ours["kl"].item() == pytest.approx(theirs["kl"].mean().item(), abs=1e-6)


def test_ppo_kl_adapts_beta_once_per_update_where_torchrl_adapts_per_forward(actor_critic_batch):
    """Why KLPenalty is ours: TorchRL 0.14.1's KLPENPPOLoss adapts beta in every forward (every
    minibatch), with ``beta.data *=`` after using it, so its loss value uses the old beta and
    its gradient the new one. Ours keeps beta within the update and applies the same rule once,
    on the batch's KL, when ``adapt`` is called after the epochs (the paper's section 4)."""
    actor, critic, batch = actor_critic_batch
    ours_loss, reference = _kl_losses(actor, critic, adaptive=True)
    ours = _merge_penalty(ours_loss(batch.clone()))
    theirs = reference(batch.clone())
    kl_term = next(term for _, term in ours_loss if isinstance(term, losses.KLPenalty))
    assert reference.beta.item() != 1.0 and kl_term.beta.item() == 1.0
    for our_key, their_key in ACTOR_CRITIC_PAIRS:
        assert ours[our_key].item() == pytest.approx(theirs[their_key].item(), abs=1e-6)
    losses.adapt_penalties(ours_loss, batch.clone())
    assert kl_term.beta.item() == reference.beta.item(), "the same rule on the same KL"
    their_grads = _grads(theirs["loss_objective"], [actor])
    same_value = _grads(ours["loss_policy"], [actor])
    new_beta = losses.Surrogate(actor) + losses.KLPenalty(
        actor, beta=reference.beta.item(), adaptive=False
    )
    new_beta_grads = _grads(losses.total(new_beta(batch.clone())), [actor])
    gap = max((a - b).abs().max().item() for a, b in zip(their_grads, same_value, strict=True))
    assert gap > 1e-4, "TorchRL's gradient is not its loss value's"
    for theirs_g, new_g in zip(their_grads, new_beta_grads, strict=True):
        torch.testing.assert_close(theirs_g, new_g, atol=1e-6, rtol=0)


@pytest.mark.parametrize("double", [False, True])
def test_dqn_matches_torchrl(double):
    """DQNLoss(loss_function="smooth_l1", delay_value=True, double_dqn=double), gamma = 0.9."""
    torch.manual_seed(0)
    env = envs.make_env("CartPole-v1")
    qnet = make_q_network(env, hidden=(16,))
    reference = DQNLoss(
        qnet,
        loss_function="smooth_l1",
        delay_value=True,
        double_dqn=double,
        action_space="categorical",
    )
    reference.make_value_estimator(gamma=0.9)
    target = losses.TargetNetwork(qnet)
    with torch.no_grad():  # move the online network away from both frozen copies
        for p in qnet.parameters():
            p.add_(0.1 * torch.randn_like(p))
    ours_loss = losses.dqn(qnet, target, gamma=0.9, double=double, loss="huber")
    terminated = torch.rand(B, 1) < 0.3
    batch = TensorDict(
        {
            "observation": torch.randn(B, 4),
            "action": torch.randint(0, 2, (B,)),
            "next": {
                "observation": torch.randn(B, 4),
                "reward": torch.randn(B, 1),
                "terminated": terminated,
                "done": terminated.clone(),
                "truncated": torch.zeros(B, 1, dtype=torch.bool),
            },
        },
        batch_size=[B],
    )
    ours = ours_loss(batch.clone())
    theirs = reference(batch.clone())
    _compare(ours, theirs, [("loss_td", "loss")], [qnet])
    assert all(p.grad is None for p in target.parameters())
