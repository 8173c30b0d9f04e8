"""The batched MuJoCo cart-pole backend against dm-control itself."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from dm_control import suite
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical
from torchrl.envs.utils import check_env_specs, step_mdp

import envs
from envs.mujoco_cartpole import MujocoCartpoleEnv


def _suite_envs(task, n):
    return [suite.load("cartpole", task, task_kwargs={"random": i}) for i in range(n)]


def _current_reward(env):
    """The float64 reward of every env's current state (before the cast to float32)."""
    return env._reward(env._qpos[:, 0], env._qpos[:, 1], env._qvel[:, 1], env._ctrl[:, 0])


@pytest.mark.parametrize("task", envs.DMC_TASKS)
def test_thousand_steps_equal_dm_control(task):
    n = 3
    ours = MujocoCartpoleEnv(task, num_envs=n)
    ours.reset()
    references = _suite_envs(task, n)
    for i, reference in enumerate(references):
        reference.reset()
        ours.set_physics_state(i, reference.physics.data.qpos, reference.physics.data.qvel)
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, size=(1000, n, 1)).astype(np.float32)
    worst = 0.0
    for t, action in enumerate(actions):
        out = ours.step(TensorDict(action=torch.from_numpy(action), batch_size=[n]))["next"]
        reward64 = _current_reward(ours)
        for i, reference in enumerate(references):
            step = reference.step(action[i])
            worst = max(
                worst,
                np.abs(out["position"][i].numpy() - step.observation["position"]).max(),
                np.abs(out["velocity"][i].numpy() - step.observation["velocity"]).max(),
                abs(reward64[i] - step.reward),
            )
            assert out["reward"][i].item() == np.float32(step.reward)
            assert out["truncated"][i].item() == step.last(), t
            np.testing.assert_array_equal(ours._qpos[i], reference.physics.data.qpos)
            np.testing.assert_array_equal(ours._qvel[i], reference.physics.data.qvel)
        assert not out["terminated"].any()
        if t == 0:
            np.testing.assert_array_equal(
                out["observation"].numpy(),
                torch.cat([out["position"], out["velocity"]], -1).float().numpy(),
            )
    # The physics is dm-control's to the bit; the pole's cosine and sine (from the hinge angle
    # here, from xmat there) to the last bits of a float64.
    assert worst <= 1e-12, worst
    assert out["truncated"].all()


@pytest.mark.parametrize("task", ["balance", "swingup"])
def test_initial_state_distribution_matches_dm_control(task):
    n = 4000
    ours = MujocoCartpoleEnv(task, num_envs=n)
    ours.set_seed(0)
    ours.reset()
    qpos, qvel = ours._qpos.copy(), ours._qvel.copy()
    reference = suite.load("cartpole", task, task_kwargs={"random": 0})
    ref_qpos, ref_qvel = [], []
    for _ in range(n):
        reference.reset()
        ref_qpos.append(reference.physics.data.qpos.copy())
        ref_qvel.append(reference.physics.data.qvel.copy())
    for ours_x, ref_x in ((qpos, np.array(ref_qpos)), (qvel, np.array(ref_qvel))):
        stderr = ref_x.std(0) / np.sqrt(n)
        assert np.all(np.abs(ours_x.mean(0) - ref_x.mean(0)) < 5 * np.sqrt(2) * stderr)
        assert np.allclose(ours_x.std(0), ref_x.std(0), rtol=0.1)
        for q in (0.05, 0.25, 0.5, 0.75, 0.95):
            gap = np.abs(np.quantile(ours_x, q, axis=0) - np.quantile(ref_x, q, axis=0))
            assert np.all(gap < 0.1 * ref_x.std(0)), (q, gap)
    if task == "balance":
        assert np.abs(qpos[:, 0]).max() <= 0.1 and np.abs(qpos[:, 1]).max() <= 0.034


def test_partial_reset_leaves_other_envs_untouched():
    env = MujocoCartpoleEnv("swingup", num_envs=4)
    env.set_seed(0)
    td = env.reset()
    for _ in range(10):
        td = env.step(td.set("action", torch.full((4, 1), 0.5, dtype=torch.float64)))["next"]
    before = [env.physics_state(i) for i in range(4)]
    mask = torch.tensor([[True], [False], [True], [False]])
    after_td = env.reset(td.clone().set("_reset", mask))
    for i in range(4):
        qpos, qvel = env.physics_state(i)
        same = np.array_equal(qpos, before[i][0]) and np.array_equal(qvel, before[i][1])
        assert same != bool(mask[i]), i
    assert torch.equal(after_td["position"][1], td["position"][1])
    assert env._steps.tolist() == [0, 10, 0, 10]


def test_truncation_resets_through_torchrl_rollout():
    env = MujocoCartpoleEnv("balance", num_envs=2)
    env.time_limit_steps = 3
    rollout = env.rollout(7, break_when_any_done=False)
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated.nonzero()[:, 1].tolist() == [2, 5, 2, 5]
    # the step after each truncation starts from a fresh initial state
    assert (rollout["position"][:, 3, 0].abs() <= 0.1).all()


def test_threads_do_not_change_results():
    def run(threads):
        env = envs.make_env("cartpole-swingup", num_envs=8, threads=threads, seed=5)
        torch.manual_seed(0)
        return env.rollout(50)["next", "position"]

    assert torch.equal(run(1), run(2))


def test_make_env_default_backend_is_mujoco_and_passes_specs():
    env = envs.make_env("cartpole-balance", num_envs=4, seed=0)
    assert isinstance(env.base_env, MujocoCartpoleEnv)
    check_env_specs(env)
    check_env_specs(envs.make_env("cartpole-swingup", num_envs=3, discrete_actions=3, seed=0))


@pytest.mark.parametrize("task", ["balance", "swingup"])
def test_written_out_reward_is_dm_controls_to_the_bit(task):
    """``_reward`` writes dm-control's ``rewards.tolerance`` out; on the same state it gives
    the same float64 values as the calls themselves (zeros and out-of-margin values included)."""
    from dm_control.utils import rewards

    n = 512
    env = MujocoCartpoleEnv(task, num_envs=n)
    env.reset()
    rng = np.random.default_rng(0)
    env._qpos[:] = rng.normal(0, 1.5, (n, 2))
    env._qvel[:] = rng.normal(0, 6, (n, 2))
    env._ctrl[:, 0] = rng.uniform(-1.5, 1.5, n)
    env._qpos[:8] = env._qvel[:8] = env._ctrl[:8] = 0.0
    env._ctrl[8:11, 0] = [-1.0, 1.0, -0.0]
    cart, cosine = env._qpos[:, 0], np.cos(env._qpos[:, 1])
    control = rewards.tolerance(env._ctrl[:, 0], margin=1, value_at_margin=0, sigmoid="quadratic")
    reference = (
        (cosine + 1)
        / 2
        * ((4 + control) / 5)
        * ((1 + rewards.tolerance(env._qvel[:, 1], margin=5)) / 2)
        * ((1 + rewards.tolerance(cart, margin=2)) / 2)
    )
    np.testing.assert_array_equal(_current_reward(env), reference)


@pytest.mark.parametrize(("task", "levels"), [("balance", 3), ("swingup", 5)])
def test_native_discrete_actions_match_the_discrete_actions_transform(task, levels):
    """The env maps discrete actions itself (no TorchRL transform in the step): the same
    rollout, to the bit, as the continuous env under ``envs.DiscreteActions``."""

    def rollout(env):
        env.set_seed(7)
        torch.manual_seed(0)
        return env.rollout(300, break_when_any_done=False)

    native = envs.make_env(f"cartpole-{task}", num_envs=4, action_repeat=2, discrete_actions=levels)
    assert list(native.transform) == []
    assert isinstance(native.action_spec_unbatched, Categorical)
    assert native.action_spec_unbatched.n == levels
    transformed = envs.make_env(f"cartpole-{task}", num_envs=4, action_repeat=2)
    transformed.append_transform(envs.DiscreteActions(levels))
    ours, theirs = rollout(native), rollout(transformed)
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True))
    for key in theirs.keys(True, True):
        assert torch.equal(ours[key], theirs[key]), key


def test_runs_in_a_torchrl_collector():
    env = envs.make_env("cartpole-balance", num_envs=16, seed=0)
    collector = Collector(env, policy=None, frames_per_batch=16 * 20, total_frames=16 * 40)
    batches = [batch for batch in collector]
    collector.shutdown()
    assert len(batches) == 2 and batches[0].shape == (16, 20)
    assert batches[1]["next", "step_count"][:, -1].squeeze(-1).tolist() == [40] * 16


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "balance", "num_envs": 0}, r"num_envs must be an int >= 1, got 0"),
        ({"task": "upright"}, r"unknown cart-pole task 'upright'; known: balance, "),
        ({"task": "balance", "threads": -2}, r"threads must be an int >= 0"),
    ],
)
def test_bad_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MujocoCartpoleEnv(**kwargs)


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_step_count_episode_reward_and_max_steps_agree_across_backends(backend):
    env = envs.make_env("cartpole-swingup", num_envs=2, max_steps=5, backend=backend, seed=0)
    rollout = env.rollout(12, break_when_any_done=False)
    assert rollout["next", "truncated"].squeeze(-1).nonzero()[:, 1].tolist() == [4, 9, 4, 9]
    assert not rollout["next", "terminated"].any()
    assert rollout["next", "step_count"][0, :6].squeeze(-1).tolist() == [1, 2, 3, 4, 5, 1]
    assert rollout["step_count"][0, :6].squeeze(-1).tolist() == [0, 1, 2, 3, 4, 0]
    rewards = rollout["next", "reward"][0, :5].squeeze(-1)
    returns = rollout["next", "episode_reward"][0, :5].squeeze(-1)
    assert torch.allclose(returns, rewards.cumsum(0), atol=1e-5)
    assert rollout["episode_reward"][0, 5].item() == 0.0
    assert rollout["next", "episode_reward"].dtype == torch.float32
    assert rollout["next", "step_count"].dtype == torch.int64


def test_cartpole_observations_match_the_env_layout():
    env = envs.make_env("cartpole-balance", num_envs=1, seed=0)
    qpos = np.array([0.3, 0.7])
    qvel = np.array([-0.2, 1.5])
    env.base_env.set_physics_state(0, qpos, qvel)
    observed = torch.from_numpy(env.base_env._observation()["observation"][0])
    built = envs.cartpole_observations(
        torch.tensor(0.7), torch.tensor(1.5), cart_position=0.3, cart_velocity=-0.2
    )
    torch.testing.assert_close(built, observed, atol=1e-6, rtol=0)


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_action_repeat_sums_the_rewards_of_repeated_control_steps(backend):
    n, repeat = 2, 2
    env = envs.make_env("cartpole-balance", num_envs=n, backend=backend, action_repeat=repeat)
    td = env.reset()
    references = _suite_envs("balance", n)
    for i, reference in enumerate(references):
        reference.reset()
        if backend == "mujoco":
            env.base_env.set_physics_state(
                i, reference.physics.data.qpos, reference.physics.data.qvel
            )
        else:
            inner = env.base_env._envs[i]._env.physics
            with inner.reset_context():
                inner.data.qpos[:] = reference.physics.data.qpos
                inner.data.qvel[:] = reference.physics.data.qvel
    actions = np.random.default_rng(2).uniform(-1, 1, size=(500, n, 1)).astype(np.float32)
    for t, action in enumerate(actions):
        td = env.step(td.set("action", torch.from_numpy(action)))
        out, td = td["next"], step_mdp(td)
        for i, reference in enumerate(references):
            steps = [reference.step(action[i]) for _ in range(repeat)]
            assert out["reward"][i].item() == pytest.approx(sum(s.reward for s in steps), abs=1e-5)
            np.testing.assert_allclose(
                out["position"][i].numpy(), steps[-1].observation["position"], atol=1e-9
            )
            assert out["truncated"][i].item() == steps[-1].last(), t
    assert out["truncated"].all() and out["step_count"].squeeze(-1).tolist() == [500, 500]
    episode_return = out["episode_reward"].squeeze(-1)
    assert (episode_return > 0).all() and (episode_return <= 1000).all()


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_action_repeat_must_divide_the_episode(backend):
    with pytest.raises(ValueError, match=r"action_repeat must be an int >= 1 that divides the "):
        envs.make_env("cartpole-balance", backend=backend, action_repeat=3)


def test_the_model_is_read_as_dm_control_reads_it_without_importing_its_suite():
    from dm_control.suite import cartpole

    from envs import mujoco_cartpole

    assert mujoco_cartpole.model_and_assets() == cartpole.get_model_and_assets()
    assert mujoco_cartpole._CART_RANGE == cartpole.Balance._CART_RANGE
    assert mujoco_cartpole._ANGLE_COSINE_RANGE == cartpole.Balance._ANGLE_COSINE_RANGE
    imported = subprocess.run(
        [sys.executable, "-c", "import sys, envs; print('dm_control.suite' in sys.modules)"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert imported.stdout.strip() == "False"
