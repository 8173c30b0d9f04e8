"""Epsilon-greedy annealing against TorchRL's, and random network distillation: running
statistics, the novelty bonus and its loss term, with numbers that can be checked by hand."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rlpipe import losses
from rlpipe.exploration import INTRINSIC_REWARD, RND, RunningMeanStd, anneal
from rlpipe.models import make_critic


def test_running_statistics_of_batches_equal_those_of_all_samples_at_once():
    stats = RunningMeanStd()
    assert (stats.mean.item(), stats.var.item(), stats.count.item()) == (0.0, 1.0, 0.0)
    stats.update(torch.tensor([1.0, 2.0, 3.0]))
    stats.update(torch.tensor([4.0, 5.0]))
    assert stats.count.item() == 5
    assert stats.mean.item() == pytest.approx(3.0)
    assert stats.var.item() == pytest.approx(2.0)  # population variance of 1..5
    assert stats.normalize(torch.tensor(5.0)).item() == pytest.approx(2 / np.sqrt(2), rel=1e-6)
    assert stats.normalize(torch.tensor(100.0), clip=5.0).item() == 5.0

    vectors = RunningMeanStd((2,))
    vectors.update(torch.tensor([[0.0, 10.0], [2.0, 10.0]]))
    vectors.update(torch.tensor([[4.0, 13.0]]))
    torch.testing.assert_close(vectors.mean, torch.tensor([2.0, 11.0], dtype=torch.float64))
    torch.testing.assert_close(vectors.var, torch.tensor([8 / 3, 2.0], dtype=torch.float64))


def _next_observations(observations: torch.Tensor) -> TensorDict:
    envs, horizon = observations.shape[:2]
    return TensorDict({"next": {"observation": observations}}, batch_size=[envs, horizon])


def test_a_state_the_predictor_has_learned_earns_a_smaller_bonus_than_a_new_one():
    torch.manual_seed(0)
    rnd = RND(5)
    seen = torch.tensor([0.1, 0.9, 0.4, -0.2, 0.3])
    new = torch.tensor([-1.5, -0.8, 0.9, 2.0, -1.0])
    before_seen = rnd.error(seen).item()
    term = losses.Distillation(rnd)
    optimizer = torch.optim.Adam(rnd.predictor.parameters(), lr=1e-2)
    batch = _next_observations(seen.expand(4, 8, 5))
    for _ in range(200):
        optimizer.zero_grad()
        losses.total(term(batch)).backward()
        optimizer.step()
    after_seen, after_new = rnd.error(seen).item(), rnd.error(new).item()
    assert after_seen < before_seen / 100, (before_seen, after_seen)
    assert after_new > 10 * after_seen, (after_new, after_seen)
    assert all(p.grad is None for p in rnd.target.parameters()), "the target stays fixed"


def test_the_bonus_is_the_error_over_the_running_std_of_the_discounted_intrinsic_return():
    """The predictor is the target with 0.5 added to its output, so every error is 0.25. With
    gamma 0.5 one env's running intrinsic return is 0.25, 0.375, 0.4375 over the first batch
    and goes on from there in the next (non-episodic: a done does not reset it)."""
    torch.manual_seed(0)
    rnd = RND(3, gamma=0.5, hidden=(4,), features=2)
    rnd.predictor.load_state_dict(rnd.target.state_dict())
    with torch.no_grad():
        rnd.predictor[-1].bias.add_(0.5)
    first = rnd.intrinsic_reward(_next_observations(torch.randn(1, 3, 3)))
    returns = [0.25, 0.375, 0.4375]
    expected = 0.25 / np.sqrt(np.var(returns))
    torch.testing.assert_close(
        first.get(INTRINSIC_REWARD), torch.full((1, 3, 1), expected, dtype=torch.float32)
    )
    second = rnd.intrinsic_reward(_next_observations(torch.randn(1, 2, 3)))
    returns += [0.46875, 0.484375]
    expected = 0.25 / np.sqrt(np.var(returns))
    torch.testing.assert_close(
        second.get(INTRINSIC_REWARD), torch.full((1, 2, 1), expected, dtype=torch.float32)
    )
    assert rnd.returns.count.item() == 5
    assert rnd.observations.count.item() == 5


def test_distillation_composes_with_the_other_terms_and_trains_only_the_predictor():
    import envs

    torch.manual_seed(0)
    env = envs.make_env("cartpole-balance", num_envs=2, seed=0)
    critic = make_critic(env, hidden=(8,))
    rnd = RND(5, hidden=(8,), features=4)
    loss = 0.5 * losses.ValueLoss(
        critic, name="value_int", target_key="value_target_int"
    ) + 2.0 * losses.Distillation(rnd)
    batch = TensorDict(
        {
            "observation": torch.randn(2, 3, 5),
            "value_target_int": torch.ones(2, 3, 1),
            "next": {"observation": torch.randn(2, 3, 5)},
        },
        batch_size=[2, 3],
    )
    out = loss(batch)
    assert set(out.keys()) >= {"loss_value_int", "loss_rnd"}
    torch.testing.assert_close(
        out["loss_rnd"], 2.0 * rnd.error(batch["next", "observation"]).mean()
    )
    losses.total(out).backward()
    assert all(p.grad is not None for p in rnd.predictor.parameters())
    assert all(p.grad is None for p in rnd.target.parameters())
    with pytest.raises(ValueError, match="envs, time"):
        rnd.intrinsic_reward(batch.reshape(-1))


@pytest.mark.parametrize(("start", "end", "steps"), [(1.0, 0.05, 20_000), (0.5, 0.1, 333)])
def test_anneal_is_torchrls_epsilon_step_to_the_bit_and_runs_past_the_end(start, end, steps):
    """``anneal`` replaces ``EGreedyModule.step`` (four tensor operations per frame): batches of
    1, 7 and 64 frames through the whole decay and past it give epsilons equal to the bit."""
    from torchrl.data import OneHot
    from torchrl.modules import EGreedyModule

    theirs, ours = (
        EGreedyModule(OneHot(4), eps_init=start, eps_end=end, annealing_num_steps=steps)
        for _ in range(2)
    )
    frames = 0
    while frames < steps + 200:
        for batch in (1, 7, 64):
            theirs.step(batch)
            anneal(ours, batch)
            frames += batch
            assert ours.eps.item() == theirs.eps.item(), f"after {frames} frames"
    assert ours.eps.item() == np.float32(end)
