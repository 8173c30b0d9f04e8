"""make_env: every id builds, passes check_env_specs, and matches the library it wraps."""

import numpy as np
import pytest
import torch
from dm_control import suite
from torchrl.envs import ActionDiscretizer, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, QValueActor

import envs


def _physics(env):
    """The dm-control Physics of copy 0 of a make_env cart-pole on the dm_control backend."""
    return env.base_env._envs[0]._env.physics


def _applied_force(env):
    """The control MuJoCo applies to copy 0 of a make_env cart-pole, on either backend."""
    if isinstance(env.base_env, envs.MujocoCartpoleEnv):
        return env.base_env._ctrl[0, 0]
    return _physics(env).data.ctrl[0]


CASES = [(env_id, {}) for env_id in envs.ENV_IDS] + [
    (f"cartpole-{task}", {"backend": "dm_control"}) for task in envs.DMC_TASKS
]


@pytest.mark.parametrize(("env_id", "options"), CASES)
@pytest.mark.parametrize("num_envs", [1, 2])
def test_every_env_passes_check_env_specs(env_id, options, num_envs):
    env = envs.make_env(env_id, num_envs=num_envs, seed=0, **options)
    check_env_specs(env)
    assert env.batch_size == torch.Size([num_envs])
    td = env.rollout(3, break_when_any_done=False)
    assert td["observation"].dtype == torch.float32
    assert td["next", "reward"].dtype == torch.float32
    assert td["next", "reward"].shape == (num_envs, 3, 1)
    for key in ("step_count", "episode_reward", "terminated", "truncated"):
        assert ("next", key) in td.keys(True)


def test_unknown_id_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown env id 'cartpole'; known ids: maze, cartpole-"):
        envs.make_env("cartpole")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"env_id": "CartPole-v1", "slip": 0.1},
            r"unknown option\(s\) 'slip' for env 'CartPole-v1'",
        ),
        ({"env_id": "cartpole-balance", "layout": "x"}, r"accepted: backend, threads, disc"),
        ({"env_id": "cartpole-balance", "backend": "gpu"}, r"backend must be 'mujoco' or 'dm_"),
        (
            {"env_id": "cartpole-balance", "backend": "dm_control", "threads": 2},
            r"threads applies to backend='mujoco' only",
        ),
        ({"env_id": "cartpole-balance", "threads": -1}, r"threads must be an int >= 0"),
        ({"env_id": "maze", "num_envs": 0}, r"num_envs must be an int >= 1, got 0"),
        ({"env_id": "maze", "max_steps": -3}, r"max_steps must be None or an int >= 1, got -3"),
        (
            {"env_id": "cartpole-swingup", "discrete_actions": 1},
            r"discrete_actions must be an int >= 2",
        ),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        envs.make_env(**kwargs)


@pytest.mark.parametrize("task", envs.DMC_TASKS)
def test_cartpole_matches_dm_control_suite(task):
    """Same physics state and actions: same observations and rewards as dm_control.suite."""
    ours = envs.make_env(f"cartpole-{task}", seed=7, backend="dm_control")
    reference = suite.load("cartpole", task)
    td = ours.reset()
    reference.reset()
    with reference.physics.reset_context():
        reference.physics.set_state(_physics(ours).get_state())
    first = reference.task.get_observation(reference.physics)
    expected = np.concatenate([first["position"], first["velocity"]])
    np.testing.assert_array_equal(td["position"].numpy()[0], first["position"])
    np.testing.assert_array_equal(td["observation"].numpy()[0], expected.astype(np.float32))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(50, 1))
    for action in actions:
        td = ours.step(td.set("action", torch.from_numpy(action[None]).float()))
        step = reference.step(action.astype(np.float32))
        obs = step.observation
        assert td["next", "position"].dtype == torch.float64
        np.testing.assert_array_equal(td["next", "position"].numpy()[0], obs["position"])
        np.testing.assert_array_equal(td["next", "velocity"].numpy()[0], obs["velocity"])
        np.testing.assert_array_equal(
            td["next", "observation"].numpy()[0],
            np.concatenate([obs["position"], obs["velocity"]]).astype(np.float32),
        )
        assert td["next", "reward"].item() == pytest.approx(step.reward, abs=1e-6)
        td = td["next"]


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_cartpole_episode_ends_by_truncation_at_1000(backend):
    env = envs.make_env("cartpole-balance", seed=0, backend=backend)
    rollout = env.rollout(1000, break_when_any_done=False)
    assert not rollout["next", "terminated"].any()
    truncated = rollout["next", "truncated"].squeeze(-1)[0]
    assert truncated.nonzero().flatten().tolist() == [999]
    assert 0 <= rollout["next", "episode_reward"][0, -1].item() <= 1000


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_cartpole_seeding_is_reproducible(backend):
    def first(seed):
        env = envs.make_env("cartpole-swingup", num_envs=2, seed=seed, backend=backend)
        return env.reset()["observation"]

    a, b, c = first(3), first(3), first(4)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(a[0], a[1])


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_discrete_actions_apply_evenly_spaced_forces(backend):
    env = envs.make_env("cartpole-balance", discrete_actions=5, seed=0, backend=backend)
    assert env.action_spec.n == 5 and env.action_spec.dtype == torch.int64
    td = env.reset()
    for k, force in enumerate([-1.0, -0.5, 0.0, 0.5, 1.0]):
        td = env.step(td.set("action", torch.tensor([k])))["next"]
        assert _applied_force(env) == pytest.approx(force)


@pytest.mark.parametrize("backend", ["mujoco", "dm_control"])
def test_discrete_actions_push_before_anything_reads_the_specs(backend):
    """TorchRL computes a transform's spec lazily; the force levels must not wait for it (a
    fresh env stepped by hand, as ``rlpipe.play`` does, applied zero force before the fix)."""
    env = envs.make_env("cartpole-balance", discrete_actions=3, seed=0, backend=backend)
    td = env.step(env.reset().set("action", torch.tensor([2])))
    assert _applied_force(env) == pytest.approx(1.0)
    assert td["next", "velocity"][0, 0] - td["velocity"][0, 0] > 0.05


def test_torchrl_action_discretizer_is_rejected_by_qvalue_actor():
    """Why envs has its own DiscreteActions (torchrl issue 2615)."""
    base = envs.make_env("cartpole-balance")
    broken = base.append_transform(ActionDiscretizer(num_intervals=5))
    with pytest.raises(ValueError, match="multi_categorical"):
        QValueActor(
            MLP(out_features=5, num_cells=[8]),
            in_keys=["observation"],
            spec=broken.action_spec_unbatched,
        )


def test_qvalue_actor_runs_on_our_discrete_actions():
    env = envs.make_env("cartpole-balance", num_envs=3, discrete_actions=5, seed=0)
    actor = QValueActor(
        MLP(out_features=5, num_cells=[8]), in_keys=["observation"], spec=env.action_spec_unbatched
    )
    rollout = env.rollout(5, actor)
    assert rollout["action"].shape == (3, 5) and rollout["action"].dtype == torch.int64
    assert rollout["action_value"].shape == (3, 5, 5)
    assert (rollout["action"] == rollout["action_value"].argmax(-1)).all()


def test_gym_cartpole_terminates_when_the_pole_falls():
    env = envs.make_env("CartPole-v1", seed=0)
    assert env.action_spec.n == 2
    always_left = env.rollout(200, lambda td: td.set("action", torch.zeros(1, dtype=torch.int64)))
    assert always_left["next", "terminated"][0, -1].item()
    assert not always_left["next", "truncated"].any()
    assert always_left.shape[1] < 100


@pytest.mark.parametrize(
    "env_id, options",
    [
        ("cartpole-balance", dict(max_steps=7, discrete_actions=3, action_repeat=2)),
        ("cartpole-swingup", dict(max_steps=9)),
        ("CartPole-v1", {}),
    ],
)
def test_one_pass_step_and_maybe_reset_gives_torchrls_two_tensordicts(env_id, options):
    """What TorchRL's Collector calls every step, on the env's arrays, against TransformedEnv's
    own path on a twin env: the same keys, dtypes and values, to the bit, through episode ends
    of every env at once (the cart-poles' step limit) and of some (CartPole-v1's falls, where
    TorchRL zeroes the reset envs' other entries)."""
    fast, twin = (envs.make_env(env_id, num_envs=6, seed=3, **options) for _ in range(2))
    state, twin_state = fast.reset(), twin.reset()
    ends = partial = 0
    for t in range(60):
        torch.manual_seed(t)
        extra = {
            "action": fast.full_action_spec["action"].rand(),
            "logits": torch.randn(6, 3),
            ("collector", "traj_ids"): torch.arange(6) + t,
        }
        for key, value in extra.items():
            state.set(key, value.clone())
            twin_state.set(key, value.clone())
        out, state = fast.step_and_maybe_reset(state)
        twin_out, twin_state = TransformedEnv._step_and_maybe_reset(twin, twin_state)
        for mine, theirs in ((out, twin_out), (state, twin_state)):
            keys = set(theirs.keys(True, True))
            assert set(mine.keys(True, True)) == keys
            for key in keys:
                assert mine[key].dtype == theirs[key].dtype, (t, key)
                assert torch.equal(mine[key], theirs[key]), (t, key)
        done = out["next", "done"].reshape(-1)
        ends += int(done.sum())
        partial += bool(done.any() and not done.all())
    assert ends >= 10
    assert partial or env_id != "CartPole-v1", "no partial reset was exercised"
