"""rlpipe.collectors: RolloutCollector gives TorchRL Collector's batches, to the bit, on tensors;
PipelinedCollector gives them one update behind, from a worker process."""

import functools
import os
import re
import signal

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

import envs
from rlpipe import collectors
from rlpipe.collectors import (
    ON_CPU,
    PipelinedCollector,
    RolloutCollector,
    make_collector,
    tensor_env,
)
from rlpipe.collectors import factory as _factory  # noqa: F401  (collectors.factory below)
from rlpipe.evaluation import evaluate
from rlpipe.models import ActorCritic, VersionedPolicy, fast_policy, make_policy, make_q_table
from rlpipe.processes.hogwild import WorkerCounts
from rlpipe.processes.workers import WorkerDied

CASES = {
    # (env id, make_env options, policy: fast (CategoricalSampler) or the actor as it is)
    "cart-pole, discrete, action repeat 2": (
        "cartpole-balance",
        dict(discrete_actions=3, action_repeat=2),
        "fast",
    ),
    "cart-pole swing-up, continuous": ("cartpole-swingup", {}, "actor"),
    "CartPole-v1 (terminations)": ("CartPole-v1", {}, "fast"),
}


def _batches(case, collector_class, batches=3, seed=7):
    env_id, options, kind = CASES[case]
    torch.manual_seed(seed)
    env = envs.make_env(env_id, num_envs=5, seed=seed, max_steps=9, **options)
    actor = make_policy(env, hidden=(8,))
    policy = fast_policy(actor) if kind == "fast" else actor
    kwargs = dict(frames_per_batch=5 * 7, total_frames=batches * 5 * 7)
    if collector_class is Collector:
        kwargs.update(auto_register_policy_transforms=False, **ON_CPU)
    collector = collector_class(env, policy, **kwargs)
    out = [batch.clone() for batch in collector]
    collector.shutdown()
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_rollout_collector_writes_the_collectors_batches_to_the_bit(case):
    """Episodes of 9 steps over batches of 7: every batch holds an autoreset, and the trajectory
    ids, the reset envs' first states and the sampled actions must all line up."""
    theirs = _batches(case, Collector)
    ours = _batches(case, RolloutCollector)
    assert len(ours) == len(theirs) == 3
    for mine, reference in zip(ours, theirs, strict=True):
        assert mine.batch_size == reference.batch_size
        keys = set(reference.keys(True, True))
        assert set(mine.keys(True, True)) == keys
        for key in keys:
            assert mine[key].dtype == reference[key].dtype, key
            torch.testing.assert_close(mine[key], reference[key], rtol=0, atol=0, msg=str(key))
    done = torch.cat([b["next", "done"] for b in ours]).sum()
    assert done >= 5, "no autoreset was exercised"


def test_make_collector_picks_the_tensor_path_only_for_tensor_step_envs():
    cart = envs.make_env("cartpole-balance", num_envs=2)
    maze = envs.make_env("maze", num_envs=2)
    gym = envs.make_env("CartPole-v1", num_envs=2, backend="gymnasium")
    assert tensor_env(cart) is not None and tensor_env(maze) is not None
    assert tensor_env(gym) is None

    class Options:
        collector_backend, device = "process", "cpu"

    for env in (cart, maze):
        collector = make_collector(
            Options(), env, make_policy(env), frames_per_batch=4, total_frames=8
        )
        assert isinstance(collector, RolloutCollector)
    policy = make_policy(gym)
    other = make_collector(Options(), gym, policy, frames_per_batch=4, total_frames=8)
    assert isinstance(other, Collector)
    other.shutdown()
    with pytest.raises(ValueError, match="steps on plain tensors"):
        RolloutCollector(gym, policy, frames_per_batch=4)
    with pytest.raises(ValueError, match="frames_per_batch 5 must be a multiple"):
        RolloutCollector(cart, make_policy(cart), frames_per_batch=5)


@pytest.mark.parametrize(
    ("env_id", "kind", "options"),
    [
        ("CartPole-v1", "fast", {}),
        ("cartpole-balance", "actor", {}),
        ("cartpole-swingup", "fast", {"discrete_actions": 3, "action_repeat": 2, "max_steps": 50}),
        ("maze", "q-table", {"slip": 0.2, "start": "uniform", "max_steps": 50}),
    ],
)
def test_evaluations_on_the_tensor_path_match_torchrls_rollout(env_id, kind, options):
    """Three evaluations in a row on one env: each must draw its resets from the env's RNG as
    TorchRL's rollout does (not after the final step), or the later ones start elsewhere. The
    cart-pole's episodes end (``max_steps``) inside the evaluations' 120 steps."""
    torch.manual_seed(0)
    env = envs.make_env(env_id, num_envs=6, seed=3, **options)
    if kind == "q-table":
        policy = make_q_table(env)
        torch.nn.init.normal_(policy.module[0].module.weight)
    else:
        actor = make_policy(env, hidden=(8,))
        policy = fast_policy(actor) if kind == "fast" else actor
    fast = [evaluate(policy, env, max_steps=120) for _ in range(3)]
    env = envs.make_env(env_id, num_envs=6, seed=3, **options)
    slow = [evaluate(policy, env, max_steps=120, tensor_path=False) for _ in range(3)]
    assert fast == slow
    assert len(set(fast)) == 3, "the evaluations did not differ: the test shows nothing"
    env = envs.make_env("CartPole-v1", num_envs=6, seed=3)
    policy = fast_policy(make_policy(env, hidden=(8,)))
    batch = RolloutCollector(
        env, policy, frames_per_batch=6, exploration_type=ExplorationType.DETERMINISTIC
    ).rollout()
    logits = policy.net(batch["observation"])
    assert torch.equal(batch["action"], logits.argmax(-1))


def test_worker_counts_add_per_worker_and_the_learner_takes_what_came_since():
    def batch(frames: int, finished: list[float]) -> TensorDict:
        done = torch.zeros(frames, 1, dtype=torch.bool)
        reward = torch.zeros(frames, 1)
        done[: len(finished)] = True
        reward[: len(finished), 0] = torch.tensor(finished)
        return TensorDict({"next": {"done": done, "episode_reward": reward}}, batch_size=[frames])

    counts = WorkerCounts.create(workers=2, start_frames=1000)
    counts.add(0, batch(8, []), seconds=(3.0, 1.0))
    assert counts.take() == (8, 1, [])
    counts.add(1, batch(16, [10.0, 20.0]), seconds=(1.0, 0.5))
    counts.add(0, batch(8, [4.0]), seconds=(0.0, 0.0), updates=2)
    assert counts.frames() == 1032
    assert counts.take() == (24, 3, [4.0, 15.0])
    assert counts.take() == (0, 0, [4.0, 15.0]), "returns stay each worker's last"
    counts.add(1, batch(8, []), seconds=(2.0, 0.5))
    assert counts.times() == {"time_collect_s": 3.0, "time_update_s": 1.0}, "a worker's mean"
    assert collectors.finished_returns(batch(4, [3.0])).tolist() == [3.0]


def _lagged_batches(env_id, batches, *, pipelined, push=True, seed=7):
    """Batches of a policy whose weights the learner moves in two steps after each batch ``k``
    it gets (by ``0.01 (k + 1)``, then by ``0.001 (k + 1)``), through a ``PipelinedCollector``
    to which it sends its weights between the two steps (``push``, as PPO does halfway through
    its epochs) or not; with ``pipelined=False``, collected in this process with the weights
    each batch should have when pushed: batch ``k + 1`` those after the first step on batch
    ``k``."""
    make = functools.partial(envs.make_env, env_id, num_envs=5, seed=seed, max_steps=9)
    torch.manual_seed(0)
    actor = make_policy(make(), hidden=(8,))
    kwargs = dict(frames_per_batch=5 * 7, total_frames=batches * 5 * 7)
    if pipelined:
        collector = PipelinedCollector(make, fast_policy(actor), seed=seed, **kwargs)
    else:
        torch.manual_seed(seed)
        collector = RolloutCollector(make(), fast_policy(actor), **kwargs)

    def move(by):
        with torch.no_grad():
            for parameter in actor.parameters():
                parameter.add_(by)

    out = []
    try:
        for k, batch in enumerate(collector):
            out.append(batch)
            if not pipelined and k >= 1:
                move(0.001 * k)  # the second step on batch k - 1, before batch k + 1
            move(0.01 * (k + 1))
            if pipelined and push:
                collector.update_policy_weights_()
                collector.update_policy_weights_()  # a second call sends nothing
            if pipelined:
                move(0.001 * (k + 1))
    finally:
        collector.shutdown()
    return out, collector


@pytest.mark.parametrize("env_id", ["cartpole-balance", "CartPole-v1"])
def test_pipelined_collector_collects_with_the_weights_sent_during_the_update(env_id):
    """Five batches across autoresets (episodes of 9 steps, batches of 7), of a Gaussian policy
    and of a categorical one: each equals, key by key, the batch collected in this process with
    the weights the learner sent while it was still updating; without a send, a batch has the
    weights of the learner's request."""
    ours, collector = _lagged_batches(env_id, 5, pipelined=True)
    reference, _ = _lagged_batches(env_id, 5, pipelined=False)
    assert len(ours) == len(reference) == 5 and collector.frames == 5 * 35
    for k, (mine, theirs) in enumerate(zip(ours, reference, strict=True)):
        assert set(mine.keys(True, True)) == set(theirs.keys(True, True))
        for key in theirs.keys(True, True):
            torch.testing.assert_close(mine[key], theirs[key], rtol=0, atol=0, msg=f"{k} {key}")
    assert torch.cat([b["next", "done"] for b in ours]).sum() >= 5, "no autoreset"
    unpushed, _ = _lagged_batches(env_id, 5, pipelined=True, push=False)
    output = "logits" if "logits" in ours[0] else "loc"
    same = [torch.equal(o[output], u[output]) for o, u in zip(ours, unpushed, strict=True)]
    assert same == [True, False, False, False, False], "the weights came at another time"


def test_pipelined_collector_reports_a_worker_that_raises_or_dies():
    env = envs.make_env("CartPole-v1", num_envs=2)
    policy = fast_policy(make_policy(env, hidden=(8,)))
    failing = functools.partial(envs.make_env, "no-such-env", num_envs=2)
    collector = PipelinedCollector(failing, policy, frames_per_batch=8, total_frames=80)
    try:
        with pytest.raises(WorkerDied, match=r"raised:(.|\n)*no-such-env"):
            next(iter(collector))
    finally:
        collector.shutdown()
    assert collector.process.exitcode is not None

    make = functools.partial(envs.make_env, "CartPole-v1", num_envs=2)
    collector = PipelinedCollector(make, policy, frames_per_batch=8, total_frames=8_000)
    try:
        batches = iter(collector)
        assert next(batches).batch_size == (2, 4)
        os.kill(collector.process.pid, signal.SIGKILL)
        with pytest.raises(WorkerDied, match=re.escape("died (exit code -9)")):
            for _ in range(3):
                next(batches)
    finally:
        collector.shutdown()
    assert collector.process.exitcode == -signal.SIGKILL


def test_a_failed_torchrl_start_gives_the_policy_back_the_tensors_its_optimizer_holds(monkeypatch):
    """TorchRL 0.14.1 puts meta tensors in the policy while it starts its workers and leaves
    them there when a start fails; a copy of the weights put back would still cut the model
    off from its optimizer (it steps tensors the model no longer uses, so learning stops)."""
    from torchrl.collectors.utils import _make_meta_policy

    model = ActorCritic(envs.make_env("cartpole-balance"), (8,))
    optimizer = torch.optim.Adam(model.parameters())
    policy = VersionedPolicy(model)

    def failing_start(env_fns, policy, **kwargs):
        _make_meta_policy(policy).__enter__()
        raise RuntimeError("worker 0 failed to initialize") from EOFError("unexpected EOF")

    monkeypatch.setattr(collectors.factory, "MultiAsyncCollector", failing_start)
    with pytest.raises(WorkerDied):
        collectors.async_collector([], policy, frames_per_batch=8, total_frames=8)
    held = optimizer.param_groups[0]["params"]
    assert all(p is q for p, q in zip(model.parameters(), held, strict=True))
    assert policy.version is model.version


@pytest.mark.parametrize(
    ("task", "options"),
    [
        ("balance", {"discrete_actions": 3, "action_repeat": 2}),
        ("balance_sparse", {"discrete_actions": 5, "action_repeat": 4}),
        ("swingup", {}),
    ],
)
def test_cart_pole_evaluations_that_compute_the_rewards_at_the_end_return_the_same(
    task, options, monkeypatch
):
    """``MujocoCartpoleEnv.returns_numpy`` (every reward in one call after the steps) against
    ``step_returns`` step by step: the same returns to the bit, on whole episodes and on
    shorter ones; an evaluation longer than the episodes takes the stepping path."""
    from envs._batched import TensorStepEnv
    from envs.mujoco_cartpole import MujocoCartpoleEnv

    taken = []
    real = MujocoCartpoleEnv.returns_numpy

    def spy(self, act, observation, steps):
        out = real(self, act, observation, steps)
        taken.append(out is not None)
        return out

    def evaluations(env_options):
        torch.manual_seed(0)
        env = envs.make_env(f"cartpole-{task}", num_envs=6, seed=3, **env_options)
        actor = make_policy(env, hidden=(8,))
        policy = fast_policy(actor) if "discrete_actions" in env_options else actor
        limit = env.base_env.time_limit_steps
        return [evaluate(policy, env, max_steps=n) for n in (limit, limit // 3, limit, limit + 3)]

    monkeypatch.setattr(MujocoCartpoleEnv, "returns_numpy", spy)
    at_the_end = evaluations(options)
    assert taken == [True, True, True, False]
    monkeypatch.setattr(MujocoCartpoleEnv, "returns_numpy", TensorStepEnv.returns_numpy)
    assert at_the_end == evaluations(options)
    assert len(set(at_the_end[:3])) == 3, "the evaluations did not differ: the test shows nothing"
