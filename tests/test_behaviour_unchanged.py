"""Refactors change no number: a tiny fixed-seed PPO run logs what it logged when recorded.

``data/ppo-CartPole-v1-seed3.json`` holds every non-time metric the run logged. It was first
recorded at 41b05e6 (before run.py's split into config, trainer, checkpoint, logs...) and
recorded again when the categorical sampler changed from ``torch.multinomial`` to the inverse
CDF of one uniform draw (the same distribution, other draws), with a larger step, four epochs
and an entropy bonus, so that the run clips and its entropy term counts; its periodic
evaluation at the budget's end was dropped when the final evaluation became the only one there.
A change that alters PPO's numbers on purpose regenerates the file from this test's options and
says why.

The file was written on one CPU; another one sums float32 vectors in another order (its SIMD
width and kernels differ), so each operation may differ in its last bit (float32's epsilon is
1.2e-7), and after tens of Adam steps, where Adam's normalised step turns a last-bit difference
of a near-zero gradient into a visible one, logged values of the first recording differed by up
to 2e-5 (relative) on an AMD EPYC. ``RTOL`` allows 50x that; a real change of behaviour
(another loss, target, schedule or seed) moves these values by percents. Values that are 0 on
one CPU may be 1e-9 on another, hence ``ATOL``.
"""

import json

import pytest

from rlpipe.plot import read_metrics
from tests.conftest import tiny_options

REFERENCE = "ppo-CartPole-v1-seed3.json"
RTOL, ATOL = 1e-3, 1e-6


def test_ppo_logs_what_it_logged_when_recorded(root, tmp_path):
    ppo, cfg = tiny_options(
        "ppo",
        tmp_path,
        env="CartPole-v1",
        seed=3,
        epochs=4,
        lr=5e-3,
        entropy_coef=0.01,
        total_frames=512,
        eval_every=256,
        lr_schedule="constant",  # recorded before CartPole-v1's default became linear
        reward_scale=1.0,  # and before PPO's default became 0.1
        collector_backend="process",  # and before PPO collected in a worker process
        log_dir=tmp_path,
    )
    summary = ppo.main(cfg)
    reference = json.loads((root / "tests" / "data" / REFERENCE).read_text())
    assert max(v for _, v in reference["metrics"]["train/clip_fraction"]) > 0.1
    assert min(v for _, v in reference["metrics"]["loss/entropy"]) < -1e-3
    logged = {
        key: [[frames, value] for frames, _, value in rows]
        for key, rows in read_metrics(tmp_path).items()
        if not key.startswith("time/")
    }
    assert sorted(logged) == sorted(reference["metrics"])
    for key, rows in reference["metrics"].items():
        assert [f for f, _ in logged[key]] == [f for f, _ in rows], key
        assert [v for _, v in logged[key]] == pytest.approx(
            [v for _, v in rows], rel=RTOL, abs=ATOL
        ), key
    assert summary["final_eval_return"] == pytest.approx(reference["final"])
    assert summary["eval_return_mean"] == pytest.approx(reference["eval"])
