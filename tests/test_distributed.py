"""--collector-backend ray: TorchRL's Ray collectors on a local Ray instance (one the tests share,
or one a run starts and stops), weights reaching the actors, the missing-extra message, a
killed actor, Ctrl-C, a two-node cluster."""

import functools
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rlpipe.collectors import ray as ray_backend
from rlpipe.models import ActorCritic, VersionedPolicy
from rlpipe.options import OptionError
from tests.conftest import (
    force_second_action,
    load_recipe,
    logged_values,
    next_batch_of_version,
    start_a3c,
    tiny_options,
)

# Ray on the loopback address only: without this a local instance (and the runs these tests
# start, which inherit the environment) talks to the machine's network address.
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

a3c = load_recipe("a3c")
ga3c = load_recipe("ga3c")
ON_RAY = {"env": "CartPole-v1", "collector_backend": "ray", "ray_workers": 2}
"""tiny_options' overrides of a run on two Ray actors."""
ppo = load_recipe("ppo")
a2c = load_recipe("a2c")

needs_ray = pytest.mark.skipif(not ray_backend.have_ray(), reason='pip install -e ".[distributed]"')
pytestmark = pytest.mark.xdist_group("ray")
"""One pytest worker runs these tests one at a time: each counts the machine's Ray actors."""


@pytest.fixture(scope="class")
def local_ray():
    """One local Ray instance for the tests that collect in this process: TorchRL's Ray
    collector joins an instance that is up (and leaves it up), so each test pays for its actors,
    not for a Ray start. The runs these tests start as processes start and stop their own."""
    import ray

    ray.init(**ray_backend.ray_init_config(ga3c.Options()))
    try:
        yield
    finally:
        ray.shutdown()


def _ray_workers():
    """Pids of this machine's Ray collector actors (processes named ray::<actor class>)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_text()
        except OSError:
            continue
        if cmdline.startswith("ray::") and "Collector" in cmdline:
            pids.append(int(entry.name))
    return pids


RAY = {"collector_backend": "ray"}


@pytest.mark.parametrize(
    ("recipe", "options", "message"),
    [
        ("ppo", {**RAY, "device": "cuda"}, "--device cuda with --collector-backend ray"),
        (
            "ppo",
            {**RAY, "num_envs": 4, "ray_workers": 3},
            "--num-envs 4 must be a multiple of --ray-workers 3",
        ),
        (
            "ppo",
            {**RAY, "ray_cpus_per_worker": 0.0},
            r"--ray-cpus-per-worker must be in \(0, inf\)",
        ),
        ("ppo", {**RAY, "ray_workers": 0}, "--ray-workers must be >= 1, got 0"),
        (
            "ga3c",
            {**RAY, "workers": 64},
            "64 Ray workers x --ray-cpus-per-worker 1 need more than the local",
        ),
        ("ppo", {"ray_address": "auto"}, "--ray-address auto applies to --collector-backend ray"),
        ("ppo", {"ray_workers": 4}, "--ray-workers 4 applies to --collector-backend ray only"),
        (
            "ga3c",
            {"ray_cpus_per_worker": 0.5},
            "--ray-cpus-per-worker 0.5 applies to --collector-backend ray only",
        ),
        (
            "ppo",
            {"collector_backend": "pipelined", "ray_workers": 4},
            "--ray-workers 4 applies to --collector-backend ray only",
        ),
        (
            "ppo",
            {"collector_backend": "fast"},
            "--collector-backend must be process, pipelined or ray, got 'fast'",
        ),
        (
            "a2c",
            {"collector_backend": "pipelined"},
            "--collector-backend must be process or ray, got 'pipelined'",
        ),
        (
            "ga3c",
            {"collector_backend": "pipelined"},
            "--collector-backend must be process or ray, got 'pipelined'",
        ),
    ],
)
def test_bad_backend_options_are_named(recipe, options, message, tmp_path):
    module = {"ga3c": ga3c, "a2c": a2c, "ppo": ppo}[recipe]
    cfg = module.Options(
        log_dir=tmp_path, total_frames=256, no_progress=True, **{"env": "CartPole-v1", **options}
    )
    with pytest.raises(OptionError, match=message):
        module.main(cfg)
    assert not (tmp_path / "metrics.csv").exists()


def test_the_learner_waits_longer_than_torchrls_60_s_for_its_actors_weight_sync(monkeypatch):
    """TorchRL's Ray weight sync waits ``_DIST_TIMEOUT`` for the actors to join its process
    group; ``ray_collector`` raises it to ``WEIGHT_SYNC_TIMEOUT`` (a loaded machine took more
    than 60 s). The constant is where the learner's side reads it: a TorchRL that renames it
    fails here, not in a run."""
    import inspect
    from datetime import timedelta

    from torchrl.weight_update import _ray

    monkeypatch.setattr(_ray, "_DIST_TIMEOUT", timedelta(seconds=60))
    ray_backend.patient_weight_sync()
    assert _ray._DIST_TIMEOUT == ray_backend.WEIGHT_SYNC_TIMEOUT > timedelta(seconds=60)
    sender = inspect.getsource(_ray.RayWeightSyncScheme._setup_distributed_connection_sender)
    assert sender.count("_DIST_TIMEOUT") == 2, "the store's and the process group's timeouts"


def test_missing_ray_names_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)
    cfg = ppo.Options(env="CartPole-v1", collector_backend="ray", log_dir=tmp_path)
    with pytest.raises(OptionError, match=r'needs Ray: pip install -e "\.\[distributed\]"'):
        ppo.main(cfg)
    assert not (tmp_path / "metrics.csv").exists()


RAY_RUNS = {
    "ppo": {"total_frames": 512, "eval_every": 256, "steps_per_env": 32, "minibatch_size": 64},
    "dqn": {"total_frames": 400, "eval_every": 200, "learning_starts": 100, "batch_size": 16},
}


@needs_ray
@pytest.mark.usefixtures("local_ray")
class TestInOneRayInstance:
    def test_ga3c_on_ray(self, tmp_path):
        _, cfg = tiny_options(
            "ga3c",
            tmp_path,
            env="CartPole-v1",
            collector_backend="ray",
            total_frames=4096,
            eval_every=2048,
            log_dir=tmp_path,
        )
        summary = ga3c.main(cfg)
        assert summary["frames"] >= 4096 and summary["updates"] >= 100
        assert json.loads((tmp_path / "summary.json").read_text()) == summary
        versions = logged_values(tmp_path)["train/batch_policy_version"]
        assert versions[-1] >= 50 > versions[0]  # the actors act with weights pushed after updates
        # a batch is as stale as the updates made from the other worker's batches while it was
        # collected: 1 when the two alternate, unbounded when the machine starves one actor (7 was
        # seen in CI), so the median is checked; without the weight pushes it would grow to ~100
        staleness = logged_values(tmp_path)["train/staleness"]
        assert statistics.median(staleness) <= 2
        assert not _ray_workers()

    @pytest.mark.parametrize("name", sorted(RAY_RUNS))
    def test_recipes_collect_on_ray_actors(self, name, tmp_path):
        recipe, cfg = tiny_options(name, tmp_path, **ON_RAY, **RAY_RUNS[name])
        summary = recipe.main(cfg)
        assert summary["frames"] == cfg.total_frames and summary["updates"] > 0
        if name == "ppo":  # the two actors' envs together make each batch
            batches, minibatches = 512 // (4 * 32), 4 * 32 // 64
            assert summary["updates"] == batches * cfg.epochs * minibatches
        assert not _ray_workers()

    def test_weights_reach_the_ray_actors_and_any_error_while_one_is_dead_is_a_worker_death(self):
        """New weights reach the actors' samplers. Then: a weight push to a killed actor fails in
        torch.distributed ("Connection closed by peer") before Ray reports the death; that error,
        too, must end as WorkerDied (CI saw it escape)."""
        cfg = ga3c.Options(
            env="CartPole-v1", collector_backend="ray", envs_per_worker=4, hidden=(16,)
        )
        model = ActorCritic(a3c.make_worker_env(cfg, 0), (16,))
        collector = ray_backend.ray_collector(
            cfg,
            [functools.partial(a3c.make_worker_env, cfg, rank) for rank in range(2)],
            VersionedPolicy(model),
            frames_per_batch=32,
            total_frames=10**9,
            sync=False,
        )
        gloo_error = RuntimeError("[gloo] Connection closed by peer [127.0.0.1]:40000")
        try:
            batches = iter(collector)
            assert next(batches)["action"].float().mean() not in (0.0, 1.0)
            force_second_action(model, version=7)
            batch = next_batch_of_version(batches, 7)
            assert (batch["action"] == 1).all()
            assert ray_backend.ray_worker_death(gloo_error, collector) == ""
            os.kill(_ray_workers()[0], signal.SIGKILL)
            deadline = time.time() + 30
            died = ""
            while not died and time.time() < deadline:
                time.sleep(0.2)
                died = ray_backend.ray_worker_death(gloo_error, collector)
            assert died.startswith("a Ray collector worker died (actor ")
            assert died.endswith("Connection closed by peer [127.0.0.1]:40000")
        finally:
            collector.shutdown()


RAY_START_S = 300.0
"""How long a run on Ray may take to train: its actors are Ray worker processes, each importing
torch and TorchRL, which on a loaded 2-core machine (the rest of the suite beside it) took
over 90 s."""


def _start(tmp_path, *extra):
    args = ("--env", "CartPole-v1", "--collector-backend", "ray", *extra)
    return start_a3c(
        tmp_path, *args, recipe="ga3c", workers=lambda _pid: _ray_workers(), within=RAY_START_S
    )


def _wait_for(condition, seconds, what):
    deadline = time.time() + seconds
    while time.time() < deadline:
        if condition():
            return
        time.sleep(0.2)
    raise AssertionError(f"{what} within {seconds:.0f} s")


@needs_ray
def test_a_killed_ray_worker_is_replaced_and_ctrl_c_then_shuts_the_ray_workers_down(tmp_path):
    """A SIGKILLed actor is a worker death: new actors, training goes on; then Ctrl-C is a
    clean stop that leaves no actor behind. (Past --max-restarts a Ray death stops the run as
    a process worker's does: the same ``supervise``, tested in test_a3c.py.)"""
    process = _start(tmp_path, "--max-restarts", "1")
    first = _ray_workers()
    os.kill(first[0], signal.SIGKILL)
    metrics = tmp_path / "metrics.csv"

    def replaced():
        text = metrics.read_text()
        return "train/worker_restarts" in text and len(set(_ray_workers()) - set(first)) >= 2

    _wait_for(replaced, RAY_START_S, "no new Ray workers")
    restarted_at = len(metrics.read_text().splitlines())
    _wait_for(lambda: len(metrics.read_text().splitlines()) > restarted_at + 5, 60, "no frames")
    process.send_signal(signal.SIGINT)
    try:
        stdout, stderr = process.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError("the run hung at Ctrl-C after a Ray worker was replaced") from None
    assert process.returncode == 0, stderr
    assert "a Ray collector worker died" in stdout and "summary:" in stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["worker_restarts"] == 1
    assert (tmp_path / "checkpoint.pt").exists()
    assert logged_values(tmp_path)["train/worker_restarts"] == [1.0]
    time.sleep(1)
    assert not _ray_workers()


@needs_ray
def test_ga3c_joins_a_two_node_cluster_by_its_address_and_uses_both_nodes(tmp_path):
    """A Ray cluster of two nodes on this machine (one CPU each, on 127.0.0.1): the run joins
    it by ``--ray-address`` and its two actors, one CPU each, fill both nodes."""
    import ray
    from ray._private.state import available_resources_per_node
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        ray.init(address=cluster.address)
        assert sum(node["Alive"] for node in ray.nodes()) == 2
        process = _start(tmp_path, "--ray-address", cluster.address)

        def full(node_resources):
            return node_resources.get("CPU", 0.0) == 0.0

        _wait_for(
            lambda: sum(map(full, available_resources_per_node().values())) == 2,
            60,
            "the actors did not fill both nodes",
        )
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=90)
        assert process.returncode == 0, stderr
        assert json.loads((tmp_path / "summary.json").read_text())["interrupted"] is True
    finally:
        ray.shutdown()
        cluster.shutdown()
