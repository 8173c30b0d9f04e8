"""The gymnasium ids rlpipe/cartpole-<task>-v0: same physics as envs.make_env, gymnasium's API."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict

import envs
from tests.test_play import rendering  # noqa: F401 - the fixture, used by name below

TASKS = list(envs.GYM_IDS)
FIELDS = ("observation", "reward", "terminated", "truncated")


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.usefixtures("rendering")
def test_every_id_passes_gymnasiums_checker(task):
    env = gym.make(envs.GYM_IDS[task], render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[-1] == 3
    assert image.std() > 0, "a blank frame"
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_a_seeded_episode_equals_make_env_step_for_step(task):
    """1000 steps from reset(seed=s): the same observations, rewards and truncation as
    envs.make_env("cartpole-<task>", seed=s) given the same actions."""
    ours = gym.make(envs.GYM_IDS[task])
    reference = envs.make_env(f"cartpole-{task}", seed=11)
    observation, _ = ours.reset(seed=11)
    td = reference.reset()
    np.testing.assert_array_equal(observation, td["observation"][0].numpy())
    actions = np.random.default_rng(2).uniform(-1, 1, size=(1000, 1)).astype(np.float32)
    for t, action in enumerate(actions):
        observation, reward, terminated, truncated, _ = ours.step(action)
        td["action"] = torch.from_numpy(action).reshape(1, 1)
        step = reference.step(td)["next"]
        td = step
        np.testing.assert_array_equal(observation, step["observation"][0].numpy())
        assert reward == step["reward"].item(), t
        assert not terminated
        assert truncated == (t == 999), t
    assert observation.dtype == np.float32 and observation.shape == (5,)


@pytest.mark.usefixtures("rendering")
def test_discrete_actions_and_action_repeat_pass_through_make():
    env = gym.make(envs.GYM_IDS["balance"], discrete_actions=5, action_repeat=4)
    assert env.action_space == gym.spaces.Discrete(5)
    env.reset(seed=0)
    steps = 0
    while True:
        _, reward, _, truncated, _ = env.step(4)
        steps += 1
        assert 0.0 <= reward <= 4.0
        if truncated:
            break
    assert steps == 250
    check_env(env.unwrapped)


def test_the_vector_env_steps_the_batch_and_resets_on_the_next_step():
    n = 4
    vector = gym.make_vec(
        envs.GYM_IDS["balance"],
        num_envs=n,
        vectorization_mode="vector_entry_point",
        action_repeat=100,
    )
    assert isinstance(vector.unwrapped, envs.CartpoleVectorEnv)
    assert vector.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    reference = envs.make_env("cartpole-balance", num_envs=n, seed=5, action_repeat=100)
    observation, _ = vector.reset(seed=5)
    td = reference.reset()
    np.testing.assert_array_equal(observation, td["observation"].numpy())
    actions = np.zeros((n, 1), dtype=np.float32)
    for _ in range(10):
        observation, reward, terminated, truncated, _ = vector.step(actions)
        td["action"] = torch.from_numpy(actions)
        td = reference.step(td)["next"]
        np.testing.assert_array_equal(observation, td["observation"].numpy())
        np.testing.assert_array_equal(reward, td["reward"][:, 0].numpy())
    assert truncated.all() and not terminated.any()
    observation, reward, terminated, truncated, _ = vector.step(np.ones((n, 1), np.float32))
    assert (reward == 0).all() and not truncated.any() and not terminated.any()
    assert np.abs(observation[:, 0]).max() <= 0.1, "balance starts within 0.1 of the centre"
    restart = reference.reset(TensorDict({"_reset": torch.ones(n, 1, dtype=torch.bool)}, [n]))
    np.testing.assert_array_equal(observation, restart["observation"].numpy())
    assert vector.observation_space.shape == (n, 5)
    vector.close()


def test_the_vector_env_steps_as_gymnasiums_own_sync_vector_env_over_the_single_envs():
    """gymnasium has no checker for vector envs; its own ``SyncVectorEnv`` over the registered
    single envs is the reference: from the same physics states, the same actions give the same
    observations, rewards and flags, through an episode's end and the next-step autoreset."""
    n, kwargs = 3, {"action_repeat": 20, "discrete_actions": 5}
    ours = gym.make_vec(
        envs.GYM_IDS["swingup"], num_envs=n, vectorization_mode="vector_entry_point", **kwargs
    )
    sync = gym.make_vec(envs.GYM_IDS["swingup"], num_envs=n, vectorization_mode="sync", **kwargs)
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    assert sync.metadata["autoreset_mode"] == ours.metadata["autoreset_mode"]
    assert (sync.single_observation_space, sync.single_action_space) == (
        ours.single_observation_space,
        ours.single_action_space,
    )
    ours.reset(seed=1)
    sync.reset(seed=2)
    batch = ours.unwrapped._env
    for i, single in enumerate(sync.envs):
        single.unwrapped._env.set_physics_state(0, *batch.physics_state(i))
    rng = np.random.default_rng(0)
    episode = 1000 // kwargs["action_repeat"]
    for t in range(episode + 1):
        actions = rng.integers(0, 5, size=n)
        got, want = ours.step(actions), sync.step(actions)
        for name, a, b in zip(FIELDS, got[:4], want[:4], strict=True):
            if t < episode or name != "observation":
                np.testing.assert_array_equal(a, b, err_msg=f"{name} at step {t}")
        assert got[3].all() if t == episode - 1 else not got[3].any()
    assert (got[1] == 0).all(), "the autoreset step returns reward 0"
    ours.close()
    sync.close()


@pytest.mark.parametrize("vector", [False, True])
def test_bad_options_are_named(vector):
    def build(**options):
        if vector:
            return gym.make_vec(
                envs.GYM_IDS["balance"],
                num_envs=2,
                vectorization_mode="vector_entry_point",
                **options,
            )
        return gym.make(envs.GYM_IDS["balance"], **options)

    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array', got 'rgb'"):
        build(render_mode="rgb")
    with pytest.raises(ValueError, match=r"action_repeat must be an int >= 1 that .* got 3"):
        build(action_repeat=3)
    with pytest.raises(ValueError, match="discrete_actions must be an int >= 2, got 1"):
        build(discrete_actions=1)
