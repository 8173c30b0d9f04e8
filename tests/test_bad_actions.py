"""A NaN, infinite or out-of-range action raises, naming the env copy and the value, on every
path: TorchRL's step, ``step_numpy``, the gymnasium id and its vector env (MuJoCo alone would
reset that copy and carry on)."""

import gymnasium
import numpy as np
import pytest
import torch

import envs


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_force_raises_on_every_cartpole_path(bad):
    env = envs.make_env("cartpole-balance", num_envs=3, seed=0)
    env.reset()
    action = torch.zeros(3, 1)
    action[1] = bad
    with pytest.raises(ValueError, match=rf"copy 1 of 3: the action \(force\) is {bad}"):
        env.step(env.reset().set("action", action))
    with pytest.raises(ValueError, match="copy 1 of 3"):
        env.base_env.step_numpy(action.numpy())
    single = gymnasium.make("rlpipe/cartpole-balance-v0")
    single.reset(seed=0)
    with pytest.raises(ValueError, match="copy 0 of 1"):
        single.step(np.array([bad], dtype=np.float32))
    vector = gymnasium.make_vec(
        "rlpipe/cartpole-balance-v0", num_envs=2, vectorization_mode="vector_entry_point"
    )
    vector.reset(seed=0)
    with pytest.raises(ValueError, match="copy 1 of 2"):
        vector.step(np.array([[0.0], [bad]], dtype=np.float32))


def test_a_finite_force_still_steps():
    env = envs.make_env("cartpole-balance", num_envs=2, seed=0)
    env.reset()
    step = env.base_env.step_numpy(np.array([[1.0], [-1.0]], dtype=np.float32))
    assert np.isfinite(step["observation"]).all()


def test_cartpole_v1_refuses_an_action_other_than_0_or_1():
    env = envs.make_env("CartPole-v1", num_envs=3, seed=0)
    env.reset()
    with pytest.raises(ValueError, match="copy 2 of 3: the action is 5, not 0"):
        env.base_env.step_numpy(np.array([0, 1, 5]))
    env.base_env.step_numpy(np.array([0, 1, 1]))
