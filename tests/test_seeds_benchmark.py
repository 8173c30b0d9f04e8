import contextlib
import importlib.util
import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def seeds():
    spec = importlib.util.spec_from_file_location("bench_seeds", ROOT / "benchmarks" / "seeds.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def record(seed, time_to_goal, final, returncode=0):
    return {
        "seed": seed,
        "returncode": returncode,
        "time_to_goal_s": time_to_goal,
        "final_eval_return": final,
    }


def test_iqm_of_ten_scores_is_the_mean_of_the_middle_six(seeds):
    iqm, low, high = seeds.iqm_interval([0, 100, 200, 300, 400, 500, 600, 700, 800, 900], reps=500)
    assert iqm == pytest.approx(450.0)
    assert 0 <= low < 450 < high <= 900


def test_iqm_ignores_an_outlier_that_moves_the_mean(seeds):
    iqm, _, _ = seeds.iqm_interval([990, 991, 992, 993, 0, 994, 995, 996], reps=200)
    assert iqm == pytest.approx((991 + 992 + 993 + 994) / 4)


def test_summary_counts_reached_held_and_quartiles_of_the_time(seeds):
    records = [
        record(0, 10.0, 990.0),
        record(1, 20.0, 960.0),
        record(2, 30.0, 400.0),
        record(3, None, 500.0),
    ]
    s = seeds.summarize(records, goal=950, within=25, reps=200)
    assert (s["seeds"], s["reached"], s["final_holds"], s["reached_within"]) == (4, 3, 2, 2)
    assert s["reached_fraction"] == 0.75 and s["final_holds_fraction"] == 0.5
    assert s["time_to_goal_median_s"] == 20.0
    assert (s["time_to_goal_q25_s"], s["time_to_goal_q75_s"]) == (15.0, 25.0)
    assert s["final_iqm"] == pytest.approx((500 + 960) / 2)


def test_summary_of_runs_that_never_reached_the_goal(seeds):
    s = seeds.summarize([record(0, None, 10.0), record(1, None, None, returncode=1)], goal=950)
    assert s["reached"] == 0 and s["time_to_goal_median_s"] is None
    assert s["failed_runs"] == 1 and s["final_holds"] == 0
    assert "within_s" not in s


def test_seed_record_reads_the_first_eval_at_the_goal_and_the_best(seeds, tmp_path):
    rows = [
        "frames,wall_time_s,key,value",
        "1000,1.0,eval/return_mean,500.0",
        "1000,1.0,train/episode_return,480.0",
        "2000,2.5,eval/return_mean,960.0",
        "3000,4.0,eval/return_mean,990.0",
        "4000,5.0,eval/return_mean,700.0",
    ]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    summary = {"frames": 4000, "wall_time_s": 5.2, "fps": 769.0, "final_eval_return": 705.0}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    r = seeds.seed_record(3, tmp_path, 950.0, 0)
    assert (r["frames_to_goal"], r["time_to_goal_s"]) == (2000, 2.5)
    assert (r["best_eval_return"], r["best_eval_frames"]) == (990.0, 3000)
    assert r["final_eval_return"] == 705.0 and r["seed"] == 3


def test_the_waits_run_from_the_spawn_to_the_exit_and_from_the_summary_to_the_exit(seeds, tmp_path):
    rows = ["frames,wall_time_s,key,value", "0,0.1,train/updates,0", "128,0.5,train/updates,1"]
    rows += ["1000,2.0,eval/return_mean,960.0"]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "summary.json").write_text(json.dumps({"frames": 1000, "wall_time_s": 3.0}))
    os.utime(tmp_path / "config.json", (1004.0, 1004.0))
    os.utime(tmp_path / "summary.json", (1008.0, 1008.0))
    r = seeds.seed_record(0, tmp_path, 950.0, 0, spawned=1000.0, ended=1008.25)
    assert r["startup_s"] == 4.0 and r["first_frame_s"] == 4.5
    assert r["keypress_to_goal_s"] == 6.0
    assert r["exit_s"] == 0.25 and r["keypress_to_exit_s"] == 8.25
    assert seeds.seed_record(0, tmp_path, 950.0, 0, spawned=1000.0)["exit_s"] is None


def test_a_tiny_benchmark_writes_its_table_and_json(seeds, tmp_path):
    tiny = ["--total-frames", "512", "--eval-every", "256", "--eval-episodes", "2"]
    tiny += ["--final-eval-episodes", "2", "--num-envs", "4", "--steps-per-env", "64"]
    argv = ["--recipe", "ppo", "--env", "CartPole-v1", "--seeds", "1", "--first-seed", "3"]
    argv += ["--out-dir", str(tmp_path), "--runs-dir", str(tmp_path / "runs"), "--tag", "tiny"]
    argv += ["--reps", "200", "--", *tiny]
    assert seeds.main(argv) == 0
    result = json.loads((tmp_path / "seeds-ppo-CartPole-v1-tiny.json").read_text())
    assert [r["seed"] for r in result["records"]] == [3]
    assert all(r["returncode"] == 0 and r["frames"] == 512 for r in result["records"])
    assert result["summary"]["seeds"] == 1 and result["summary"]["goal"] == 475
    assert result["extra_options"] == tiny
    config = json.loads((tmp_path / "runs" / "seed3" / "config.json").read_text())
    assert (config["seed"], config["total_frames"], config["env"]) == (3, 512, "CartPole-v1")
    assert result["records"][0]["peak_rss_mb"] > 100, "a torch process's resident memory"
    waited = result["records"][0]
    assert 0 < waited["exit_s"] < waited["keypress_to_exit_s"]
    assert waited["first_frame_s"] < waited["keypress_to_exit_s"]
    table = (tmp_path / "seeds-ppo-CartPole-v1-tiny.md").read_text()
    assert "| 3 | 0 | 512 |" in table and "final return IQM" in table and "peak RSS MB" in table


@pytest.mark.parametrize(
    "recipe, summary, meets",
    [
        ("q_learning", {"max_abs_q_error": 0.01, "greedy_optimal": 1.0}, True),
        ("q_learning", {"max_abs_q_error": 0.01, "greedy_optimal": 0.0}, False),
        ("q_learning", {"max_abs_q_error": 0.2, "greedy_optimal": 1.0}, False),
        ("sarsa", {"max_abs_q_error": 1.4, "greedy_optimal": 1.0}, True),
        ("td_evaluation", {"mc_max_abs_error": 0.02, "td0_max_abs_error": 0.03}, True),
        ("td_evaluation", {"mc_max_abs_error": 0.01, "td0_max_abs_error": 0.06}, False),
    ],
)
def test_tabular_recipes_are_judged_by_their_criteria_against_the_exact_solution(
    seeds, tmp_path, recipe, summary, meets
):
    (tmp_path / "summary.json").write_text(json.dumps({"frames": 100, **summary}))
    (tmp_path / "metrics.csv").write_text("frames,wall_time_s,key,value\n")
    r = seeds.seed_record(0, tmp_path, None, 0, recipe=recipe)
    assert r["meets_criteria"] is meets and r["reported"] == summary
    assert r["time_to_goal_s"] is None
    s = seeds.summarize([r, {**r, "meets_criteria": False}], goal=None, reps=200)
    assert s["meets_criteria"] == int(meets) and s["final_holds"] == 0


def test_a_tiny_maze_benchmark_reports_the_criteria(seeds, tmp_path):
    argv = ["--recipe", "q_learning", "--env", "maze", "--seeds", "1", "--out-dir", str(tmp_path)]
    argv += ["--reps", "200", "--", "--total-frames", "2000"]
    assert seeds.main(argv) == 0
    result = json.loads((tmp_path / "seeds-q_learning-maze.json").read_text())
    (record,) = result["records"]
    assert record["meets_criteria"] is False, "2000 frames do not learn Q*"
    assert set(record["reported"]) == {"max_abs_q_error", "greedy_optimal"}
    table = (tmp_path / "seeds-q_learning-maze.md").read_text()
    assert "criteria: max |Q - Q*| <= 0.05" in table and "| 0 / 1 |" in table


def test_an_env_without_a_goal_needs_one_for_a_return_recipe(seeds, capsys):
    with pytest.raises(SystemExit):
        seeds.main(["--recipe", "ppo", "--env", "maze"])
    error = capsys.readouterr().err
    assert "--env maze has no return goal and ppo no criteria: give --goal" in error


def test_a_baseline_runs_each_seed_with_the_old_code_and_removes_its_tree(
    seeds, tmp_path, monkeypatch
):
    """--baseline HEAD: the committed code beside this checkout's; PPO on a fixed seed is
    deterministic, so where the checkout's changes keep its numbers both runs end alike. The
    tree it ran is gone afterwards (other tests may hold trees of their own meanwhile)."""
    trees = []
    make_tree = seeds.baseline_tree

    @contextlib.contextmanager
    def recorded(revision):
        with make_tree(revision) as tree:
            trees.append(tree)
            yield tree

    monkeypatch.setattr(seeds, "baseline_tree", recorded)
    tiny = ["--total-frames", "512", "--eval-every", "256", "--eval-episodes", "2"]
    tiny += ["--final-eval-episodes", "2", "--num-envs", "4", "--steps-per-env", "64"]
    argv = ["--recipe", "ppo", "--env", "CartPole-v1", "--seeds", "1", "--first-seed", "3"]
    argv += ["--out-dir", str(tmp_path), "--runs-dir", str(tmp_path / "runs"), "--tag", "tiny"]
    argv += ["--reps", "200", "--baseline", "HEAD", "--", *tiny]
    assert seeds.main(argv) == 0
    (tree,) = trees
    assert str(tree) not in _worktrees() and not tree.exists()
    result = json.loads((tmp_path / "seeds-ppo-CartPole-v1-tiny-vs-HEAD.json").read_text())
    (new,), (old,) = result["records"], result["baseline_records"]
    assert new["returncode"] == old["returncode"] == 0 and new["frames"] == old["frames"] == 512
    assert result["baseline_summary"]["seeds"] == 1
    log = (tmp_path / "runs" / "seed3-baseline.log").read_text()
    assert (tmp_path / "runs" / "seed3-baseline" / "summary.json").is_file(), log
    table = (tmp_path / "seeds-ppo-CartPole-v1-tiny-vs-HEAD.md").read_text()
    assert "| this checkout | 1 |" in table and "| HEAD | 1 |" in table
    assert "HEAD's figure over this checkout's" in table and "At HEAD:" in table


def _worktrees() -> str:
    listed = ["git", "-C", str(ROOT), "worktree", "list", "--porcelain"]
    return subprocess.run(listed, capture_output=True, text=True, check=True).stdout


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seeds", "0"], "--seeds must be >= 1, got 0"),
        (["--tag", "two words"], "--tag must be letters, digits, - and _, got 'two words'"),
        (["--recipe", "sac"], "invalid choice: 'sac'"),
        (["--baseline", "no-such-rev"], "--baseline must be a git revision of"),
    ],
)
def test_bad_arguments_are_named_before_any_run(seeds, argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exited:
        seeds.main([*argv, "--out-dir", str(tmp_path)])
    assert exited.value.code == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
