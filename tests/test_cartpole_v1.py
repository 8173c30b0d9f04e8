"""The batched CartPole-v1 against gymnasium's own env."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import envs


def test_trajectories_match_gymnasium_step_for_step():
    ours = envs.make_env("CartPole-v1", num_envs=3, seed=0)
    td = ours.reset()
    rng = np.random.default_rng(1)
    references = []
    for i in range(3):
        ref = gym.make("CartPole-v1")
        ref.reset(seed=i)
        ref.unwrapped.state = ours.base_env._state[i].copy()
        references.append(ref)
    alive = [True] * 3
    compared = 0
    for _ in range(200):
        actions = rng.integers(0, 2, 3)
        td["action"] = torch.as_tensor(actions)
        td = ours.step(td)
        nxt = td["next"]
        for i, ref in enumerate(references):
            if not alive[i]:
                continue
            obs, reward, terminated, truncated, _ = ref.step(int(actions[i]))
            np.testing.assert_array_equal(nxt["observation"][i].numpy(), obs)
            assert nxt["reward"][i].item() == reward
            assert nxt["terminated"][i].item() == terminated
            assert nxt["truncated"][i].item() == truncated
            compared += 1
            alive[i] = not (terminated or truncated)
        if not any(alive):
            break
        td = td["next"].exclude("reward", "done", "terminated", "truncated")
    assert not any(alive), "every copy should have terminated under random actions"
    assert compared > 30


def test_truncation_at_gymnasium_limit_and_max_steps():
    limit = gym.spec("CartPole-v1").max_episode_steps
    assert envs.make_env("CartPole-v1").base_env.time_limit_steps == limit
    env = envs.make_env("CartPole-v1", num_envs=2, max_steps=4, seed=0)
    rollout = env.rollout(4, break_when_any_done=False)
    assert rollout["next", "truncated"][:, -1].all()
    assert not rollout["next", "truncated"][:, :-1].any()
    assert (rollout["next", "step_count"][:, -1] == 4).all()
    assert (rollout["next", "episode_reward"][:, -1] == 4.0).all()


def test_specs_seeding_and_initial_states():
    env = envs.make_env("CartPole-v1", num_envs=4, seed=3)
    check_env_specs(env)
    first = envs.make_env("CartPole-v1", num_envs=4, seed=3).reset()["observation"]
    again = envs.make_env("CartPole-v1", num_envs=4, seed=3).reset()["observation"]
    torch.testing.assert_close(first, again)
    states = envs.make_env("CartPole-v1", num_envs=4000, seed=0).reset()["observation"]
    assert states.abs().max() <= 0.05
    assert states.mean().abs() < 0.002
    assert abs(states.std().item() - 0.1 / 12**0.5) < 0.002


def test_done_envs_reset_on_their_own_in_a_rollout():
    env = envs.make_env("CartPole-v1", num_envs=8, seed=0)
    rollout = env.rollout(120, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    assert done.any()
    counts = rollout["step_count"].squeeze(-1)
    after_done = torch.zeros_like(done)
    after_done[:, 1:] = done[:, :-1]
    assert (counts[after_done] == 0).all()


def test_both_backends_agree_on_keys_and_bad_backend_is_named():
    fast = envs.make_env("CartPole-v1", num_envs=2, seed=0)
    slow = envs.make_env("CartPole-v1", num_envs=2, seed=0, backend="gymnasium")
    assert set(fast.rollout(3).keys(True)) == set(slow.rollout(3).keys(True))
    with pytest.raises(ValueError, match="backend must be 'numpy' or 'gymnasium', got 'gpu'"):
        envs.make_env("CartPole-v1", backend="gpu")
