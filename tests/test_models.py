"""Models built from specs run on every env whose action space they support."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import envs
from rlpipe.models import (
    CategoricalSampler,
    DuelingHead,
    PlainMLP,
    fast_policy,
    make_critic,
    make_policy,
    make_q_network,
    make_q_table,
    mlp,
)


@pytest.mark.parametrize("env_id", ["maze", "cartpole-swingup", "CartPole-v1"])
def test_policy_and_critic_from_specs(env_id):
    env = envs.make_env(env_id, num_envs=3, seed=0)
    policy, critic = make_policy(env, hidden=(8,)), make_critic(env, hidden=(8,))
    rollout = env.rollout(4, policy, break_when_any_done=False)
    assert env.action_spec.is_in(rollout["action"][:, 0])
    assert rollout["action_log_prob"].shape == (3, 4)
    assert critic(rollout)["state_value"].shape == (3, 4, 1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = policy(rollout[:, :1].clone())["action"]
        b = policy(rollout[:, :1].clone())["action"]
    assert torch.equal(a, b)


def test_dueling_head_by_hand():
    """Features fixed at tanh(atanh 0.5) = 0.5: V = 0.5 + 0.5 + 1 = 2, A = (4, 0, -1) with mean
    1, so Q = V + A - mean A = (5, 1, 0), whose mean over actions is V."""
    head = DuelingHead(4, 3, hidden=(2,))
    with torch.no_grad():
        for layer in head.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()
        head.trunk[0][0].bias.fill_(float(torch.atanh(torch.tensor(0.5))))
        head.value.weight.fill_(1.0)
        head.value.bias.fill_(1.0)
        head.advantage.weight.copy_(torch.tensor([[2.0, 0.0], [0.0, 0.0], [0.0, -2.0]]))
        head.advantage.bias.copy_(torch.tensor([3.0, 0.0, 0.0]))
    q = head(torch.randn(5, 4))
    torch.testing.assert_close(q, torch.tensor([[5.0, 1.0, 0.0]]).expand(5, 3))


@pytest.mark.parametrize("dueling", [False, True])
def test_q_network_acts_greedily_on_known_values(dueling):
    env = envs.make_env("cartpole-balance", num_envs=2, discrete_actions=5, seed=0)
    qnet = make_q_network(env, hidden=(8,), dueling=dueling)
    values = torch.tensor([0.0, 3.0, 1.0, 2.0, -1.0])
    with torch.no_grad():
        for layer in qnet.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()
        last = qnet.module[0].module.advantage if dueling else qnet.module[0].module[-1]
        last.bias.copy_(values)
    td = env.rollout(3, qnet)
    expected = values - values.mean() if dueling else values
    assert td["action_value"].shape == (2, 3, 5)
    torch.testing.assert_close(td["action_value"], expected.expand(2, 3, 5))
    assert (td["action"] == 1).all()
    torch.testing.assert_close(td["chosen_action_value"], expected[1].expand(2, 3, 1))


def test_q_table_starts_at_zero_and_reads_q_of_the_cell():
    env = envs.make_env("maze", num_envs=1, seed=0)
    table = make_q_table(env)
    weight = table.module[0].module.weight
    assert weight.shape == (4, 11) and torch.all(weight == 0)
    with torch.no_grad():
        weight[2, 7] = 3.0
    td = env.reset()
    td["observation"] = torch.nn.functional.one_hot(torch.tensor([7]), 11).float()
    assert table(td)["action_value"][0].tolist() == [0.0, 0.0, 3.0, 0.0]


def test_categorical_sampler_acts_as_the_actor_does():
    env = envs.make_env("CartPole-v1", num_envs=4, seed=0)
    actor = make_policy(env, hidden=(8,))
    sampler = fast_policy(actor)
    assert isinstance(sampler, CategoricalSampler)
    assert set(sampler.parameters()) == set(actor.parameters())
    td = env.reset()
    out = sampler(td.clone())
    dist = actor.get_dist(td.clone())
    torch.testing.assert_close(out["logits"], actor(td.clone())["logits"])
    torch.testing.assert_close(out["action_log_prob"], dist.log_prob(out["action"]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = sampler(td.clone())["action"]
        torch.testing.assert_close(greedy, actor(td.clone())["action"])
    torch.manual_seed(0)
    big = td[:1].expand(20000).clone()
    frequency = sampler(big)["action"].float().mean()
    expected = dist.probs[0, 1]
    assert abs(frequency - expected) < 0.02


def test_categorical_sampler_draws_each_of_several_actions_at_its_probability():
    """The inverse-CDF draw on 5 actions whose probabilities differ (a biased last layer)."""
    env = envs.make_env("cartpole-balance", num_envs=1, seed=0, discrete_actions=5)
    actor = make_policy(env, hidden=(8,))
    with torch.no_grad():
        actor.module[0].module[-1].bias.copy_(torch.tensor([2.0, -1.0, 0.5, 0.0, -3.0]))
    sampler = fast_policy(actor)
    td = env.reset()
    probs = actor.get_dist(td.clone()).probs[0]
    torch.manual_seed(1)
    actions = sampler(td.expand(50000).clone())["action"]
    frequency = torch.bincount(actions, minlength=5).float() / actions.numel()
    assert actions.min() >= 0 and actions.max() <= 4
    torch.testing.assert_close(frequency, probs, atol=0.01, rtol=0)
    assert probs.max() > 0.5 and probs.min() < 0.01, "the probabilities do not differ enough"


def test_fast_policy_keeps_a_continuous_actor():
    env = envs.make_env("cartpole-balance")
    actor = make_policy(env, hidden=(8,))
    assert fast_policy(actor) is actor


def test_orthogonal_init_starts_the_policy_near_uniform_with_orthogonal_weights():
    env = envs.make_env("cartpole-balance", num_envs=64, seed=0, discrete_actions=3)
    torch.manual_seed(0)
    policy = make_policy(env, hidden=(64, 64), init="orthogonal")
    critic = make_critic(env, hidden=(64, 64), init="orthogonal")
    layers = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]
    first, last = layers[0].weight, layers[-1].weight
    torch.testing.assert_close(first.T @ first, 2.0 * torch.eye(5), atol=1e-5, rtol=0)
    torch.testing.assert_close(last @ last.T, 1e-4 * torch.eye(3), atol=1e-8, rtol=0)
    assert all(not layer.bias.any() for layer in layers)
    critic_last = [m for m in critic.modules() if isinstance(m, torch.nn.Linear)][-1].weight
    torch.testing.assert_close(critic_last @ critic_last.T, torch.eye(1), atol=1e-5, rtol=0)
    probs = policy(env.reset())["logits"].softmax(-1)
    default_probs = make_policy(env, hidden=(64, 64))(env.reset())["logits"].softmax(-1)
    assert (probs - 1 / 3).abs().max() < 0.02 < (default_probs - 1 / 3).abs().max()
    with pytest.raises(ValueError, match="init must be one of default, orthogonal, got 'xavier'"):
        make_policy(env, init="xavier")


def test_plain_mlp_computes_the_networks_forward_and_follows_its_parameters():
    torch.manual_seed(0)
    net, other = mlp(5, 3, (8, 8)), mlp(5, 3, (8, 8))
    plain = PlainMLP(net)
    x = torch.randn(4, 5)
    assert torch.equal(plain(x), net(x))
    net.load_state_dict(other.state_dict())
    assert torch.equal(plain(x), other(x)), "load_state_dict copies into the same parameters"
    net.double().share_memory()
    assert plain(x.double()).dtype == torch.float64
    assert torch.equal(plain(x.double()), other.double()(x.double()))
