"""Loss terms, estimators and compositions on 3-4 element batches, checked by hand.

Discounts are readable (gamma = 0.5); the policy has fixed probabilities p = (0.25, 0.75) so
log-probabilities are ln 0.25 and ln 0.75.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, QValueActor

import envs
from rlpipe import losses
from rlpipe.estimators import (
    MonteCarloEstimator,
    NStepEstimator,
    gae,
    returns_to_go,
    scale_rewards,
    td0,
)
from rlpipe.models import make_critic, make_policy, make_q_table

LN_P = (math.log(0.25), math.log(0.75))


def fixed_actor():
    """pi(0|s) = 0.25, pi(1|s) = 0.75 for every s (a linear layer with zero weights)."""
    layer = nn.Linear(1, 2)
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.copy_(torch.tensor([0.0, math.log(3.0)]))
    return ProbabilisticActor(
        TensorDictModule(layer, ["observation"], ["logits"]),
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )


class FirstFeature(nn.Module):
    """V(s) = s[0]: a critic whose values can be read off the observations."""

    def forward(self, observation):
        return observation[..., :1]


def value_of_first_feature():
    return TensorDictModule(FirstFeature(), ["observation"], ["state_value"])


def batch(**entries):
    n = len(next(iter(entries.values())))
    return TensorDict(entries, batch_size=[n])


# ---- estimators -------------------------------------------------------------------------------


def test_returns_to_go_by_hand():
    reward = torch.tensor([1.0, 2.0, 3.0, 4.0]).reshape(4, 1)
    done = torch.tensor([False, True, False, False]).reshape(4, 1)
    G = returns_to_go(reward, done, gamma=0.5).flatten().tolist()
    # episode 1: G0 = 1 + 0.5 * 2 = 2, G1 = 2; episode 2 (cut by the batch): G2 = 3 + 0.5 * 4 = 5
    assert G == [2.0, 2.0, 5.0, 4.0]
    boot = torch.full((4, 1), 8.0)
    G = returns_to_go(reward, done, gamma=0.5, bootstrap=boot).flatten().tolist()
    # cuts after t = 1 and t = 3 take 0.5 * 8 = 4: G1 = 6, G0 = 1 + 3 = 4, G3 = 8, G2 = 7
    assert G == [4.0, 6.0, 7.0, 8.0]


def test_returns_to_go_batched_envs_are_independent():
    reward = torch.tensor([[1.0, 1.0], [2.0, 0.0]]).unsqueeze(-1)
    done = torch.zeros(2, 2, 1, dtype=torch.bool)
    assert returns_to_go(reward, done, gamma=0.5).squeeze(-1).tolist() == [[1.5, 1.0], [2.0, 0.0]]


def _episode(terminated_last: bool):
    """Three steps, observations s0..s2 with V = 1, 2, 3; next states V = 2, 3, 10."""
    obs = torch.tensor([[1.0], [2.0], [3.0]])
    nxt = torch.tensor([[2.0], [3.0], [10.0]])
    last = torch.tensor([[False], [False], [terminated_last]])
    return batch(
        observation=obs,
        next=TensorDict(
            {
                "observation": nxt,
                "reward": torch.tensor([[1.0], [0.0], [2.0]]),
                "done": last.clone(),
                "terminated": last.clone(),
                "truncated": torch.zeros(3, 1, dtype=torch.bool),
            },
            batch_size=[3],
        ),
    )


def test_monte_carlo_baselines_by_hand():
    td = _episode(terminated_last=True)
    # G2 = 2, G1 = 0 + 0.5 * 2 = 1, G0 = 1 + 0.5 * 1 = 1.5
    MonteCarloEstimator(gamma=0.5)(td)
    assert td["value_target"].flatten().tolist() == [1.5, 1.0, 2.0]
    assert td["advantage"].flatten().tolist() == [1.5, 1.0, 2.0]
    MonteCarloEstimator(gamma=0.5, baseline="mean")(td)
    assert td["advantage"].flatten().tolist() == pytest.approx([0.0, -0.5, 0.5])
    MonteCarloEstimator(gamma=0.5, baseline=value_of_first_feature())(td)
    assert td["advantage"].flatten().tolist() == [0.5, -1.0, -1.0]


@pytest.mark.parametrize("terminated", [True, False])
def test_n_step_bootstraps_on_truncation_not_termination(terminated):
    td = _episode(terminated_last=terminated)
    if not terminated:  # the batch ends mid-episode: a cut, bootstrapped from V(s3) = 10
        td["next", "done"][-1] = False
    NStepEstimator(gamma=0.5, critic=value_of_first_feature())(td)
    tail = 0.0 if terminated else 10.0
    R2 = 2.0 + 0.5 * tail
    R1 = 0.0 + 0.5 * R2
    R0 = 1.0 + 0.5 * R1
    assert td["value_target"].flatten().tolist() == [R0, R1, R2]
    assert td["advantage"].flatten().tolist() == [R0 - 1.0, R1 - 2.0, R2 - 3.0]


def test_scaled_rewards_scale_the_targets_and_leave_the_logged_return():
    td = _episode(terminated_last=True)
    td["next", "episode_reward"] = torch.full_like(td["next", "reward"], 3.0)
    scaled = scale_rewards(td.clone(), 0.1)
    assert scaled["next", "reward"].flatten().tolist() == pytest.approx([0.1, 0.0, 0.2])
    assert scaled["next", "episode_reward"].flatten().tolist() == [3.0, 3.0, 3.0]
    NStepEstimator(gamma=0.5, critic=value_of_first_feature())(scaled)
    # terminated at the end: R2 = 0.2, R1 = 0 + 0.5 R2, R0 = 0.1 + 0.5 R1
    assert scaled["value_target"].flatten().tolist() == pytest.approx([0.15, 0.1, 0.2])
    assert scale_rewards(td, 1.0)["next", "reward"].flatten().tolist() == [1.0, 0.0, 2.0]


def test_n_step_truncation_inside_the_segment_bootstraps():
    td = _episode(terminated_last=False)
    td["next", "done"][0] = True  # step 0 was truncated by a time limit; V(s1') = 2
    td["next", "truncated"][0] = True
    NStepEstimator(gamma=0.5, critic=value_of_first_feature())(td)
    # R0 = 1 + 0.5 * V(next of step 0) = 1 + 1 = 2 (not 1 + 0.5 * R1)
    assert td["value_target"][0].item() == 2.0


def test_td0_and_gae_by_hand():
    td = _episode(terminated_last=True)
    td0(gamma=0.5, critic=value_of_first_feature())(td)
    # targets r + 0.5 V(s') (V(s') = 0 at termination): 1 + 1 = 2, 0 + 1.5, 2 + 0
    assert td["value_target"].flatten().tolist() == [2.0, 1.5, 2.0]
    assert td["advantage"].flatten().tolist() == [1.0, -0.5, -1.0]
    # deltas 1.0, -0.5, -1.0; A2 = -1, A1 = -0.5 + 0.25 * -1 = -0.75, A0 = 1 + 0.25 * -0.75
    td = _episode(terminated_last=True).unsqueeze(0)
    gae(gamma=0.5, lmbda=0.5, critic=value_of_first_feature())(td)
    assert td["advantage"].flatten().tolist() == pytest.approx([0.8125, -0.75, -1.0])


def test_bad_estimator_options():
    with pytest.raises(ValueError, match="gamma must be in"):
        MonteCarloEstimator(gamma=1.1)
    with pytest.raises(ValueError, match="baseline must be"):
        MonteCarloEstimator(gamma=0.5, baseline="median")
    with pytest.raises(ValueError, match="lmbda must be in"):
        gae(gamma=0.5, lmbda=2.0, critic=value_of_first_feature())


# ---- policy terms -----------------------------------------------------------------------------


def _policy_batch(**extra):
    return batch(
        observation=torch.zeros(3, 1),
        action=torch.tensor([1, 0, 1]),
        advantage=torch.tensor([[2.0], [-1.0], [1.0]]),
        **extra,
    )


def test_policy_gradient_by_hand():
    out = losses.PolicyGradient(fixed_actor())(_policy_batch())
    expected = -(LN_P[1] * 2 + LN_P[0] * -1 + LN_P[1] * 1) / 3
    assert out["loss_policy"].item() == pytest.approx(expected)


def test_surrogates_by_hand():
    # old log-probs chosen so that ratio = 1.5, 0.5, 1.0
    old = torch.tensor([LN_P[1] - math.log(1.5), LN_P[0] - math.log(0.5), LN_P[1]])
    td = _policy_batch(action_log_prob=old)
    td["advantage"] = torch.tensor([[1.0], [1.0], [-1.0]])
    plain = losses.Surrogate(fixed_actor())(td)
    assert plain["loss_policy"].item() == pytest.approx(-(1.5 + 0.5 - 1.0) / 3)
    clipped = losses.ClippedSurrogate(fixed_actor(), epsilon=0.2)(td)
    # min(1.5, 1.2) = 1.2; min(0.5, 0.8) = 0.5; min(-1, -1) = -1
    assert clipped["loss_policy"].item() == pytest.approx(-(1.2 + 0.5 - 1.0) / 3)
    assert clipped["clip_fraction"].item() == pytest.approx(2 / 3)


def test_decoupled_surrogate_by_hand():
    """Hilton et al.'s decoupled objective: the ratio to the proximal policy is clipped, and each
    sample weighted by pi_prox / pi_behaviour; with the proximal policy the behaviour one, it
    is PPO's clipped surrogate."""
    # proximal log-probs chosen so that r = pi / pi_prox = 1.5, 0.5, 1.0, and behaviour ones so
    # that the weights pi_prox / pi_behaviour are 2, 1, 0.5
    proximal = torch.tensor([LN_P[1] - math.log(1.5), LN_P[0] - math.log(0.5), LN_P[1]])
    behaviour = proximal - torch.tensor([math.log(2.0), 0.0, math.log(0.5)])
    td = _policy_batch(action_log_prob=behaviour, proximal=proximal)
    td["advantage"] = torch.tensor([[1.0], [1.0], [-1.0]])
    decoupled = losses.ClippedSurrogate(fixed_actor(), epsilon=0.2, proximal_key="proximal")(td)
    assert decoupled["loss_policy"].item() == pytest.approx(-(2 * 1.2 + 1 * 0.5 - 0.5 * 1.0) / 3)
    assert decoupled["clip_fraction"].item() == pytest.approx(2 / 3)
    assert decoupled["proximal_weight"].item() == pytest.approx(3.5 / 3)
    td["proximal"] = td["action_log_prob"].clone()
    same = losses.ClippedSurrogate(fixed_actor(), epsilon=0.2, proximal_key="proximal")(td)
    plain = losses.ClippedSurrogate(fixed_actor(), epsilon=0.2)(td)
    assert same["loss_policy"].item() == pytest.approx(plain["loss_policy"].item())
    current = losses.action_log_prob(fixed_actor(), td)
    assert torch.allclose(current, torch.tensor([LN_P[1], LN_P[0], LN_P[1]]))
    assert not current.requires_grad
    plain_sum = losses.ClippedSurrogate(fixed_actor(), epsilon=0.2) + losses.Entropy(fixed_actor())
    losses.set_proximal(plain_sum, td)
    assert torch.equal(td["proximal"], td["action_log_prob"]), "a plain loss wrote an entry"
    decoupled_sum = plain_sum + losses.ClippedSurrogate(
        fixed_actor(), epsilon=0.2, proximal_key="proximal", name="decoupled"
    )
    losses.set_proximal(decoupled_sum, td)
    assert torch.equal(td["proximal"], current)


def test_entropy_and_kl_by_hand():
    entropy = -(0.25 * LN_P[0] + 0.75 * LN_P[1])
    out = losses.Entropy(fixed_actor())(_policy_batch())
    assert out["loss_entropy"].item() == pytest.approx(entropy)
    # stored old logits (0, 0): uniform; KL(u || p) = 0.5 ln(0.5 / 0.25) + 0.5 ln(0.5 / 0.75)
    td = _policy_batch(logits=torch.zeros(3, 2))
    kl = 0.5 * math.log(2.0) + 0.5 * math.log(0.5 / 0.75)
    out = losses.KLPenalty(fixed_actor(), beta=3.0, adaptive=False)(td)
    assert out["kl"].item() == pytest.approx(kl)
    assert out["loss_kl"].item() == pytest.approx(3.0 * kl)


def test_adaptive_beta_holds_within_an_update_then_rises_above_target_and_falls_below():
    actor = fixed_actor()
    far = _policy_batch(logits=torch.zeros(3, 2))  # KL = 0.1438 > 1.5 * 0.01
    term = losses.KLPenalty(actor, beta=1.0, target_kl=0.01)
    for _ in range(3):
        assert term(far)["beta"].item() == 1.0, "beta is fixed within a policy update"
    assert term.adapt(far) == pytest.approx(0.5 * math.log(2.0) + 0.5 * math.log(0.5 / 0.75))
    assert term.beta.item() == 2.0
    near = _policy_batch(logits=torch.tensor([[0.0, math.log(3.0)]]).expand(3, 2))  # KL = 0
    assert term.adapt(near) == pytest.approx(0.0, abs=1e-7)
    assert term.beta.item() == 1.0
    within = losses.KLPenalty(actor, beta=1.0, target_kl=0.1)  # 0.1/1.5 < 0.1438 < 0.15
    within.adapt(far)
    assert within.beta.item() == 1.0
    fixed = losses.KLPenalty(actor, beta=1.0, target_kl=0.01, adaptive=False)
    fixed.adapt(far)
    assert fixed.beta.item() == 1.0
    combined = losses.Surrogate(actor) + losses.KLPenalty(actor, beta=4.0, target_kl=0.01)
    logged = losses.adapt_penalties(combined, far)
    assert logged["train/kl_after_update"] == pytest.approx(0.1438, abs=1e-4)
    assert logged["train/kl_beta"] == 8.0


def test_value_loss_by_hand():
    td = batch(
        observation=torch.tensor([[1.0], [2.0], [3.0]]),
        value_target=torch.tensor([[2.0], [2.0], [5.0]]),
    )
    assert losses.ValueLoss(value_of_first_feature())(td)["loss_value"].item() == pytest.approx(
        5 / 3
    )
    huber = losses.ValueLoss(value_of_first_feature(), loss="huber")(td)["loss_value"].item()
    assert huber == pytest.approx((0.5 + 0.0 + 1.5) / 3)  # 0.5 x^2 if |x| < 1 else |x| - 0.5


# ---- composition ------------------------------------------------------------------------------


def test_composition_weights_and_signs():
    actor = fixed_actor()
    td = _policy_batch(value_target=torch.zeros(3, 1))
    loss = (
        losses.PolicyGradient(actor)
        + 0.5 * losses.ValueLoss(value_of_first_feature())
        - 0.01 * losses.Entropy(actor)
    )
    out = loss(td)
    entropy = -(0.25 * LN_P[0] + 0.75 * LN_P[1])
    assert out["loss_entropy"].item() == pytest.approx(-0.01 * entropy)
    assert out["entropy"].item() == pytest.approx(entropy)
    assert out["loss_value"].item() == 0.0
    assert losses.total(out).item() == pytest.approx(out["loss_policy"].item() - 0.01 * entropy)
    assert losses.total((2.0 * loss)(td)).item() == pytest.approx(2 * losses.total(out).item())
    assert losses.total((loss / 4)(td)).item() == pytest.approx(losses.total(out).item() / 4)
    halved = losses.Entropy(actor) / 2
    assert halved(td)["loss_entropy"].item() == pytest.approx(entropy / 2)
    with pytest.raises(ValueError, match=r"terms named \['entropy'\] appear twice"):
        losses.Entropy(actor) + losses.Entropy(actor)
    renamed = losses.Entropy(actor) + losses.Entropy(actor, name="entropy_2")
    assert set(renamed(td).keys()) >= {"loss_entropy", "loss_entropy_2"}


def _actor_critic_batch():
    """A small actor and critic on CartPole-v1 and 6 steps of theirs, with random advantages
    and value targets."""
    torch.manual_seed(0)
    env = envs.make_env("CartPole-v1")
    actor, critic = make_policy(env, hidden=(8,)), make_critic(env, hidden=(8,))
    td = env.rollout(6, actor)
    td["advantage"] = torch.randn(1, 6, 1)
    td["value_target"] = torch.randn(1, 6, 1)
    return actor, critic, td


def test_gradients_go_only_where_they_should():
    actor, critic, td = _actor_critic_batch()
    out = losses.a2c(actor, critic)(td)
    policy_only = torch.autograd.grad(
        out["loss_policy"], list(critic.parameters()), allow_unused=True
    )
    assert all(g is None for g in policy_only)
    entropy_only = torch.autograd.grad(
        out["loss_entropy"], list(critic.parameters()), allow_unused=True
    )
    assert all(g is None for g in entropy_only)
    value_only = torch.autograd.grad(out["loss_value"], list(actor.parameters()), allow_unused=True)
    assert all(g is None for g in value_only)
    assert all(
        g is not None for g in torch.autograd.grad(out["loss_value"], list(critic.parameters()))
    )


class LayerCalls(torch.overrides.TorchFunctionMode):
    """Counts the linear ops that use ``weight``, however the network is called (module or
    ``rlpipe.models.PlainMLP``)."""

    def __init__(self, weight: torch.Tensor) -> None:
        super().__init__()
        self.weight, self.count = weight, 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func is nn.functional.linear and len(args) > 1 and args[1] is self.weight:
            self.count += 1
        return func(*args, **(kwargs or {}))


def test_a_loss_sum_runs_each_actor_once_with_the_gradients_of_separate_terms():
    actor, critic, td = _actor_critic_batch()
    calls = LayerCalls(next(actor.parameters()))
    combined = losses.a2c(actor, critic, entropy_coef=0.01)
    with calls:
        total = losses.total(combined(td))
    assert calls.count == 1, "policy gradient and entropy share one actor forward"
    shared = torch.autograd.grad(total, list(actor.parameters()))
    with calls:
        separate = sum(
            weight * term(td)[f"loss_{term.name}"]
            for weight, term in combined
            if term.name != "value"
        )
    assert calls.count == 3, "outside a LossSum each term runs the actor"
    for a, b in zip(shared, torch.autograd.grad(separate, list(actor.parameters())), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-7)


def test_terms_share_a_pass_only_when_given_it_and_a_term_without_passes_still_composes():
    actor, _, td = _actor_critic_batch()
    calls = LayerCalls(next(actor.parameters()))
    passes = losses.Passes(td)
    with calls:
        gradient = losses.PolicyGradient(actor)(td, passes=passes)
        entropy = losses.Entropy(actor)(td, passes=passes)
    assert calls.count == 1, "two terms given one Passes run the actor once"
    alone = losses.PolicyGradient(actor)(td)["loss_policy"]
    torch.testing.assert_close(gradient["loss_policy"], alone, rtol=0, atol=0)

    class MeanAction(losses.LossTerm):
        name = "mean_action"

        def forward(self, batch):
            return self.output(batch["action"].float().mean())

    out = (losses.Entropy(actor) + 2.0 * MeanAction())(td)
    assert out["loss_mean_action"].item() == pytest.approx(2 * td["action"].float().mean().item())
    torch.testing.assert_close(out["loss_entropy"], entropy["loss_entropy"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="another batch"):
        losses.Entropy(actor)(td.clone(), passes=passes)


def test_target_network_is_frozen_and_updates():
    torch.manual_seed(0)
    online = nn.Linear(3, 2)
    hard = losses.TargetNetwork(online, period=2)
    soft = losses.TargetNetwork(online, tau=0.25)
    start = online.weight.detach().clone()
    with torch.no_grad():
        online.weight.add_(1.0)
    hard.update(online)
    assert torch.equal(hard.network.weight, start)
    hard.update(online)
    assert torch.equal(hard.network.weight, online.weight)
    soft.update(online)
    assert torch.allclose(soft.network.weight, start + 0.25)
    assert not any(p.requires_grad for p in hard.parameters())
    with pytest.raises(ValueError, match="tau must be in"):
        losses.TargetNetwork(online, tau=0.0)


# ---- tabular TD through the modules -----------------------------------------------------------


def _transition(s, a, r, s2, a2, terminated=False):
    n = 11
    return TensorDict(
        {
            "observation": nn.functional.one_hot(torch.tensor([s]), n).float(),
            "action": torch.tensor([a]),
            "next": {
                "observation": nn.functional.one_hot(torch.tensor([s2]), n).float(),
                "action": torch.tensor([a2]),
                "reward": torch.tensor([[r]]),
                "terminated": torch.tensor([[terminated]]),
                "done": torch.tensor([[terminated]]),
            },
        },
        batch_size=[1],
    )


@pytest.mark.parametrize("method", ["q_learning", "sarsa"])
def test_tabular_update_is_exact(method):
    torch.manual_seed(0)
    env = envs.make_env("maze")
    table: QValueActor = make_q_table(env)
    weight = table.module[0].module.weight  # [A, S]: weight[a, s] = Q(s, a)
    with torch.no_grad():
        weight.copy_(torch.randn_like(weight))
    Q = weight.detach().T.clone()
    alpha, gamma, s, a, r, s2, a2 = 0.1, 0.5, 3, 2, -1.0, 4, 1
    loss = (
        losses.q_learning(table, gamma=gamma)
        if method == "q_learning"
        else losses.sarsa(table, gamma=gamma)
    )
    optimizer = torch.optim.SGD(table.parameters(), lr=alpha)
    optimizer.zero_grad()
    losses.total(loss(_transition(s, a, r, s2, a2))).backward()
    optimizer.step()
    bootstrap = Q[s2].max() if method == "q_learning" else Q[s2, a2]
    expected = Q.clone()
    expected[s, a] += alpha * (r + gamma * bootstrap - Q[s, a])
    torch.testing.assert_close(weight.detach().T, expected, atol=1e-7, rtol=0)


def test_td_target_on_termination_does_not_bootstrap():
    env = envs.make_env("maze")
    table = make_q_table(env)
    with torch.no_grad():
        table.module[0].module.weight.fill_(5.0)
    out = losses.TDLoss(table, gamma=0.5, loss="mse")(
        _transition(0, 0, 10.0, 1, 0, terminated=True)
    )
    assert out["loss_td"].item() == pytest.approx((10.0 - 5.0) ** 2)
    out = losses.TDLoss(table, gamma=0.5, loss="mse")(_transition(0, 0, 10.0, 1, 0))
    assert out["loss_td"].item() == pytest.approx((10.0 + 2.5 - 5.0) ** 2)


def test_td_loss_reports_per_sample_errors_and_leaves_the_batch_alone():
    table = make_q_table(envs.make_env("maze"))
    with torch.no_grad():
        table.module[0].module.weight.fill_(5.0)
    batch = torch.cat(
        [_transition(0, 0, 10.0, 1, 0, terminated=True), _transition(0, 0, 1.0, 1, 0)]
    )
    keys = set(batch.keys(True))
    out = losses.TDLoss(table, gamma=0.5, loss="mse")(batch)
    # |y - Q|: terminated 10 - 5; bootstrapped 1 + 0.5 * 5 - 5
    torch.testing.assert_close(out["sample_td_error"], torch.tensor([5.0, 1.5]))
    assert set(batch.keys(True)) == keys
    assert "train/sample_td_error" not in losses.metrics(out)
    assert losses.metrics(out)["train/td_error"] == pytest.approx(3.25)


def test_target_network_keeps_its_update_phase_through_a_checkpoint():
    online = nn.Linear(3, 2)
    target = losses.TargetNetwork(online, period=2)
    target.update(online)
    restored = losses.TargetNetwork(online, period=2)
    restored.load_state_dict(target.state_dict())
    with torch.no_grad():
        online.weight.add_(1.0)
    restored.update(online)
    assert int(restored.calls) == 2
    assert torch.equal(restored.network.weight, online.weight)


def test_bad_term_options():
    actor = fixed_actor()
    with pytest.raises(ValueError, match="epsilon must be in"):
        losses.ClippedSurrogate(actor, epsilon=1.5)
    with pytest.raises(ValueError, match="loss must be one of huber, mse, half_mse, got 'l3'"):
        losses.ValueLoss(value_of_first_feature(), loss="l3")
    with pytest.raises(ValueError, match="target must be one of"):
        losses.TDLoss(make_q_table(envs.make_env("maze")), gamma=0.5, target="expected")
    with pytest.raises(ValueError, match="needs discrete actions"):
        make_q_table(envs.make_env("cartpole-balance"))


def test_pair_weights_count_each_key_once():
    from rlpipe.tabular import pair_weights

    assert pair_weights(torch.tensor([3, 5, 3, 3])).tolist() == pytest.approx(
        [1 / 3, 1, 1 / 3, 1 / 3]
    )
    pairs = torch.tensor([[0, 1], [0, 2], [0, 1]])
    assert pair_weights(pairs).tolist() == pytest.approx([0.5, 1.0, 0.5])


def test_tabular_update_moves_a_pair_once_towards_its_mean_target():
    """Two envs hit (s=3, a=2) in one step, with rewards -1 and 3 from a terminal s'=4: one
    update of size alpha towards their mean (1), alpha decayed linearly by the frames, epsilon
    annealed by the batch's size."""
    from torchrl.modules import EGreedyModule

    from rlpipe.config import TabularControlOptions
    from rlpipe.td_control import tabular_update

    env = envs.make_env("maze")
    table = make_q_table(env)
    weight = table.module[0].module.weight
    with torch.no_grad():
        weight.fill_(2.0)
    batch = torch.cat(
        [_transition(3, 2, -1.0, 4, 0, terminated=True), _transition(3, 2, 3.0, 4, 0, True)]
    )
    cfg = TabularControlOptions(alpha=0.5, alpha_end=0.1, total_frames=100, eps_frames=10)
    exploration = EGreedyModule(env.action_spec, eps_init=0.5, eps_end=0.1, annealing_num_steps=10)
    optimizer = torch.optim.SGD(table.parameters(), lr=cfg.alpha)
    stats = tabular_update(
        cfg, batch, losses.q_learning(table, gamma=0.9), optimizer, exploration, 50
    )
    assert stats["train/alpha"] == pytest.approx(0.3)
    assert weight[2, 3].item() == pytest.approx(2.0 + 0.3 * (1.0 - 2.0))
    assert (weight.detach() == 2.0).sum().item() == weight.numel() - 1, "no other pair moved"
    assert stats["train/epsilon"] == pytest.approx(0.5 - 0.4 * 2 / 10)


def test_a_term_of_weight_zero_is_logged_and_adds_nothing_to_the_gradients():
    """PPO's default entropy weight is 0: the term's entries are still in the output, outside
    the graph, and the gradients are those of the sum without it, to the bit."""
    torch.manual_seed(0)
    env = envs.make_env("CartPole-v1", num_envs=4, seed=0)
    actor, critic = make_policy(env, hidden=(8,)), make_critic(env, hidden=(8,))
    batch = env.rollout(6, actor, break_when_any_done=False).reshape(-1)
    batch["advantage"] = torch.randn(24, 1)
    batch["value_target"] = torch.randn(24, 1)
    params = [*actor.parameters(), *critic.parameters()]

    def gradients(loss):
        out = loss(batch)
        grads = torch.autograd.grad(losses.total(out), params)
        return out, grads

    surrogate = losses.ClippedSurrogate(actor, epsilon=0.2) + 0.5 * losses.ValueLoss(critic)
    with_zero, grads = gradients(surrogate - 0.0 * losses.Entropy(actor))
    _, without = gradients(surrogate)
    assert not with_zero["loss_entropy"].requires_grad
    assert with_zero["entropy"] > 0
    for a, b in zip(grads, without, strict=True):
        assert torch.equal(a, b)
    weighted, _ = gradients(surrogate - 0.01 * losses.Entropy(actor))
    assert weighted["loss_entropy"].requires_grad


def test_a_scheduled_weight_follows_the_run_and_is_logged():
    from rlpipe.schedules import Schedule

    actor = fixed_actor()
    td = _policy_batch(value_target=torch.zeros(3, 1))
    entropy = -(0.25 * LN_P[0] + 0.75 * LN_P[1])
    coef = Schedule(0.02, 0.0, length=1000)
    loss = losses.PolicyGradient(actor) - coef * losses.Entropy(actor)
    for frames, weight in [(0, 0.02), (500, 0.01), (1000, 0.0), (5000, 0.0)]:
        out = loss.progress(frames=frames)(td)
        assert out["loss_entropy"].item() == pytest.approx(-weight * entropy)
        assert out["weight_entropy"].item() == pytest.approx(-weight)
        assert losses.metrics(out)["train/weight_entropy"] == pytest.approx(-weight)
    by_updates = losses.Entropy(actor) * Schedule(1.0, 3.0, length=10, unit="updates") / 2
    out = by_updates.progress(frames=10**6, updates=5)(td)
    assert out["loss_entropy"].item() == pytest.approx(1.0 * entropy)
    assert "Schedule" not in repr(loss) and "0.02->0 over 1000 frames" in repr(loss)
    with pytest.raises(ValueError, match="unit must be one of frames, updates, got 'steps'"):
        Schedule(1.0, 0.0, length=10, unit="steps")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"length must be an int >= 1 \(frames\), got 0"):
        Schedule(1.0, 0.0, length=0)


def test_a_missing_key_names_the_key_and_what_writes_it():
    actor, critic, td = _actor_critic_batch()
    td["action_log_prob"] = td["action_log_prob"].detach()
    q_table = make_q_table(envs.make_env("maze"))
    tabular = _transition(0, 1, 1.0, 1, 0)
    cases = [
        (losses.PolicyGradient(actor), td),
        (
            losses.ClippedSurrogate(actor, proximal_key="proximal"),
            td.set("proximal", td["action_log_prob"]),
        ),
        (losses.KLPenalty(actor), td),
        (losses.Entropy(actor), td),
        (losses.ValueLoss(critic), td),
        (losses.TDLoss(q_table, gamma=0.5, target="sarsa", loss="half_mse"), tabular),
    ]
    for term, complete in cases:
        term(complete)
        assert term.reads
        for key in term.reads:
            name = key if isinstance(key, str) else "/".join(key)
            with pytest.raises(losses.MissingKeyError) as caught:
                term(complete.exclude(key))
            message = str(caught.value)
            assert f"{type(term).__name__}(name={term.name!r}) reads {name!r}" in message
            assert losses.WRITERS.get(key, "the recipe must set it") in message
            assert key in losses.WRITERS or key == "proximal", key
    summed = losses.a2c(actor, critic)
    with pytest.raises(losses.MissingKeyError, match=r"reads 'advantage'.*a value estimator"):
        summed(td.exclude("advantage"))


def _markdown_table(text: str, heading: str) -> list[list[str]]:
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows[2:]]


def _keys_of(cell: str) -> set[str]:
    import re

    return set(re.findall(r"`([a-z_/]+)`", cell))


def _written(before, after) -> set[str]:
    def names(td):
        return {k if isinstance(k, str) else "/".join(k) for k in td.keys(True, True)}

    return names(after) - names(before)


def test_the_key_table_is_what_the_estimators_and_collectors_write(root):
    from torchrl.collectors import Collector

    rows = {
        row[0]: row
        for row in _markdown_table((root / "docs/losses.md").read_text(), "The key table")
    }
    env = envs.make_env("CartPole-v1", num_envs=2, seed=0)
    actor, critic = make_policy(env, hidden=(8,)), make_critic(env, hidden=(8,))
    collector = Collector(
        env, actor, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=False
    )
    collected = next(iter(collector))
    collector.shutdown()
    collector_row = next(row for name, row in rows.items() if name.startswith("a collector"))
    stored = {"action_log_prob", "logits", "loc", "scale"}
    table = _keys_of(collector_row[2]) - {"make_policy"}
    written = _written(TensorDict({}, []), collected)
    assert table - {"loc", "scale"} <= written
    assert {
        k
        for k in written
        if not k.startswith(
            (
                "collector/",
                "step_count",
                "next/step_count",
                "episode_reward",
                "next/episode_reward",
                "done",
                "terminated",
                "truncated",
            )
        )
    } <= table | stored
    estimators = {
        "`MonteCarloEstimator`": MonteCarloEstimator(gamma=0.9),
        "`NStepEstimator` (A2C, A3C)": NStepEstimator(gamma=0.9, critic=critic),
        "`td0` (TorchRL's)": td0(gamma=0.9, critic=critic),
        "`gae` (TorchRL's)": gae(gamma=0.9, lmbda=0.9, critic=critic),
    }
    for name, estimator in estimators.items():
        _, reads, writes = rows[name]
        out = collected.clone()
        with torch.no_grad():
            estimator(out)
        assert _written(collected, out) == _keys_of(writes), name
        declared = {k if isinstance(k, str) else "/".join(k) for k in estimator.in_keys}
        if name != "`MonteCarloEstimator`":
            assert declared == _keys_of(reads), name


def test_the_writing_a_term_example_runs(root, capsys):
    from tests.test_readme import _python_block

    code = _python_block((root / "docs/losses.md").read_text(), "Writing a term")
    namespace: dict = {}
    exec(compile(code, "docs/losses.md", "exec"), namespace)
    logged = losses.metrics(namespace["out"])
    assert {"loss/policy", "loss/imitation", "loss/return", "loss/entropy"} <= set(logged)
    assert logged["train/weight_entropy"] == pytest.approx(-0.005)
    assert namespace["actor"].module[0].module[0].weight.grad is not None
    printed = capsys.readouterr().out
    assert "ValueLoss(name='value') reads 'value_target'" in printed
    assert "a value estimator" in printed
