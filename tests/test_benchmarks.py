"""Every benchmark script starts (its imports are current: --help runs it as __main__), and
benchmarks/update.py on a few steps: every case, the baseline ratio, the floor, the files;
a3c.py's defaults and memory reading by hand; distributed.py's transport timings on a few
batches and its tables. benchmarks/seeds.py's statistics, tabular criteria and memory:
tests/test_seeds_benchmark.py."""

import csv
import importlib.util
import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_benchmark(name, monkeypatch):
    """``benchmarks/<name>.py`` imported as module ``bench_<name>``."""
    spec = importlib.util.spec_from_file_location(
        f"bench_{name}", ROOT / "benchmarks" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, f"bench_{name}", module)  # its dataclasses look it up
    spec.loader.exec_module(module)
    return module


def test_a_bad_baseline_revision_is_named(monkeypatch):
    update = load_benchmark("update", monkeypatch)
    options = update.Options(baseline="no-such-rev", repeats=2, blocks=1, compile=False)
    with pytest.raises(SystemExit, match=r"--baseline must be a git revision of .*'no-such-rev'"):
        update.main(options)


def test_update_benchmark_times_every_step_against_a_baseline(tmp_path, monkeypatch):
    update = load_benchmark("update", monkeypatch)
    results = update.main(
        update.Options(baseline="HEAD", repeats=2, blocks=1, out_dir=tmp_path, compile=False)
    )
    assert [r["what"].split(" ")[0] for r in results] == ["A3C", "PPO", "DQN"]
    for r in results:
        assert set(r["whole_ms"]) == {"rlpipe", "baseline"}
        assert all(v > 0 for v in [*r["whole_ms"].values(), *r["parts_ms"].values()])
        assert r["plain_torch_ms"] > 0
    text = (tmp_path / "update.md").read_text()
    assert "losses, estimators at HEAD ms" in text and "rlpipe / plain torch" in text
    assert text.count("x |") == 6, "a speed-up and a ratio to plain torch per step"
    saved = json.loads((tmp_path / "update.json").read_text())
    assert saved["options"]["baseline"] == "HEAD" and len(saved["results"]) == 3


def test_throughput_benchmark_measures_a_baseline_revision_and_the_step_layers(
    tmp_path, monkeypatch
):
    spec = importlib.util.spec_from_file_location("bench_tp", ROOT / "benchmarks" / "throughput.py")
    throughput = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_tp", throughput)
    spec.loader.exec_module(throughput)
    options = throughput.Options(
        sizes=[4],
        threads=[1],
        min_time=0.05,
        methods=["A3C worker Collector"],
        baseline="HEAD",
        layer_envs=4,
        out_dir=tmp_path,
    )
    records = throughput.main(options)
    assert [r["method"] for r in records] == ["A3C worker Collector", "A3C worker Collector @ HEAD"]
    assert all(r["steps_per_s"] > 0 and len(r["repeats_steps_per_s"]) == 1 for r in records)
    text = (tmp_path / "throughput.md").read_text()
    assert "| A3C worker Collector / A3C worker Collector @ HEAD | 1 |" in text
    assert "| + TorchRL EnvBase.step |" in text and "| current us | HEAD us |" in text
    saved = json.loads((tmp_path / "throughput.json").read_text())
    assert set(saved["layers"]) == {"current", "HEAD"}
    assert all(value > 0 for value in saved["layers"]["current"].values())
    with pytest.raises(SystemExit, match=r"unknown --methods \['nope'\]"):
        throughput.main(throughput.Options(methods=["nope"], out_dir=tmp_path))
    with pytest.raises(SystemExit, match=r"--repeats must be >= 1, got 0"):
        throughput.main(throughput.Options(repeats=0, out_dir=tmp_path))
    with pytest.raises(
        SystemExit, match=r"--layer-envs must be >= 0 \(0: no layer table\), got -1"
    ):
        throughput.main(throughput.Options(layer_envs=-1, out_dir=tmp_path))
    with pytest.raises(SystemExit, match=r"--baseline 'no-such-rev' is not a revision of"):
        throughput.main(throughput.Options(baseline="no-such-rev", sizes=[1], out_dir=tmp_path))


BENCHMARKS = [
    "a3c",
    "distributed",
    "evaluation",
    "faults",
    "gym_learner",
    "reimplemented",
    "results_table",
    "seeds",
    "throughput",
    "update",
]


def test_the_reimplemented_benchmark_times_each_piece_against_upstream(tmp_path, monkeypatch):
    module = load_benchmark("reimplemented", monkeypatch)
    assert module.main(["--repeats", "1", "--min-time", "0.01", "--out-dir", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "reimplemented.json").read_text())["rows"]
    assert len(rows) == 6 and all(r["rlpipe_us"] > 0 and r["upstream_us"] > 0 for r in rows)
    assert "| A3C worker batch (128 frames) |" in (tmp_path / "reimplemented.md").read_text()
    with pytest.raises(SystemExit):
        module.main(["--repeats", "0", "--out-dir", str(tmp_path / "none")])
    assert not (tmp_path / "none").exists()


def test_the_evaluation_benchmark_times_the_final_evaluation_on_one_thread_and_on_more(
    tmp_path, monkeypatch
):
    module = load_benchmark("evaluation", monkeypatch)
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert module.main(["--repeats", "1", "--min-time", "0.01", "--out-dir", str(tmp_path)]) == 0
    payload = json.loads((tmp_path / "evaluation.json").read_text())
    assert [(r["episodes"], r["threads"]) for r in payload["rows"]] == [(5, 1), (20, 1), (20, 2)]
    assert all(r["seconds"] > 0 for r in payload["rows"])
    assert "| final (20 episodes, 2 threads) |" in (tmp_path / "evaluation.md").read_text()
    with pytest.raises(SystemExit):
        module.main(["--min-time", "0", "--out-dir", str(tmp_path / "none")])
    assert not (tmp_path / "none").exists()


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_benchmark_starts(name, monkeypatch, capsys):
    script = ROOT / "benchmarks" / f"{name}.py"
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    with pytest.raises(SystemExit) as exited:
        runpy.run_path(str(script), run_name="__main__")
    assert exited.value.code == 0
    assert "usage" in capsys.readouterr().out.lower()


def test_every_benchmark_is_listed():
    scripts = {p.stem for p in (ROOT / "benchmarks").glob("*.py") if not p.stem.startswith("_")}
    assert scripts == set(BENCHMARKS)


def test_the_gym_learner_benchmark_names_the_library_it_needs(monkeypatch):
    """Stable-Baselines3 is not a dependency: without it the benchmark says how to get it."""
    spec = importlib.util.spec_from_file_location(
        "bench_gym_learner", ROOT / "benchmarks" / "gym_learner.py"
    )
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_gym_learner", module)
    spec.loader.exec_module(module)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(SystemExit, match="pip install stable-baselines3"):
        module.main(module.Options(seeds=[0]))


def test_fault_benchmark_reads_a_growing_metrics_file(tmp_path, monkeypatch):
    faults = load_benchmark("faults", monkeypatch)
    path = tmp_path / "metrics.csv"
    tail = faults.MetricsTail(path)
    assert tail.update() == (0, float("-inf"))
    path.write_text("frames,wall_time_s,key,value\n128,1.0,loss/policy,0.5\n256,2.0,eval/ret")
    assert tail.update() == (128, float("-inf")), "a line still being written is not read"
    with open(path, "a") as handle:
        handle.write(
            "urn_mean,612.5\n512,3.0,eval/return_mean,951.0\n640,4.0,eval/return_mean,3.0\n"
        )
    assert tail.update() == (640, 951.0)


def test_fault_benchmark_follows_the_metrics_file_the_runs_write(tmp_path, monkeypatch):
    """The runs write ``metrics.csv`` with csv's ``\\r\\n`` line ends, and a resumed run appends
    to it: reading on from where it stopped, the tail sees each new line whole."""
    faults = load_benchmark("faults", monkeypatch)
    path = tmp_path / "metrics.csv"
    tail = faults.MetricsTail(path)
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frames", "wall_time_s", "key", "value"])
        for frames in range(71552, 71552 + 40 * 128, 128):
            writer.writerow([frames, "3.394", "time/fps", "21080.807310474138"])
    assert tail.update() == (71552 + 39 * 128, float("-inf"))
    tail.frames = 0
    with open(path, "a", newline="") as handle:
        csv.writer(handle).writerow([53632, "3.044", "eval/return_mean", "963.8"])
    assert tail.update() == (53632, 963.8)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--runs", "0"], "--runs must be >= 1, got 0"),
        (["--kills", "0"], "--kills must be >= 1, got 0"),
        (["--kill-every", "0"], "--kill-every must be > 0, got 0.0"),
    ],
)
def test_fault_benchmark_names_a_bad_argument_before_any_run(argv, message, capsys, monkeypatch):
    faults = load_benchmark("faults", monkeypatch)
    with pytest.raises(SystemExit) as exited:
        faults.main(argv)
    assert exited.value.code == 2
    assert message in capsys.readouterr().err


def test_the_a3c_benchmark_reads_the_recipes_defaults_and_its_memory(monkeypatch):
    bench = load_benchmark("a3c", monkeypatch)
    assert bench.load_a3c_default("action_repeat") == 2
    assert bench.load_a3c_default("envs_per_worker") == 16
    assert bench.load_a3c_default("workers") == max(2, os.cpu_count() or 2)
    resident = bench._kib(Path("/proc/self/status"), "VmRSS")
    assert 10_000 < resident < 50_000_000, "this test process's resident memory, in KiB"


def test_the_distributed_benchmark_times_a_batch_and_a_push_and_tabulates_them(monkeypatch):
    bench = load_benchmark("distributed", monkeypatch)
    local = bench.transport("in-process", batches=3)
    moved = bench.transport("process", batches=3)
    assert local["frames"] == moved["frames"] == 16 * 8, "the recipe's default worker batch"
    assert local["s_per_batch"] > 0 and moved["s_per_batch"] > 0
    assert local["s_per_push"] != local["s_per_push"], "nothing to push in-process: NaN"
    assert moved["s_per_push"] > 0
    moved["overhead_s_per_batch"] = moved["s_per_batch"] - local["s_per_batch"]
    run = {"backend": "process", "seed": 0, "frames": 4096, "wall_time_s": 2.0, "fps": 2048.0}
    run |= {"updates_per_s": 16.0, "time_to_eval_950_s": None, "final_eval_return": 512.25}
    text = bench.tables({"training": [run], "transport": [local, moved]})
    assert "| process | 0 | 4,096 | 2.0 | 2,048 | 16 | not reached | 512.2 |" in text
    assert f"| in-process | 128 | {1000 * local['s_per_batch']:.2f} | - | - |" in text
    overhead = f"{1000 * moved['overhead_s_per_batch']:.2f}"
    assert f"| process | 128 | {1000 * moved['s_per_batch']:.2f} | {overhead} |" in text
    with pytest.raises(SystemExit, match=r"--backends must be process and/or ray, got \['tcp'\]"):
        bench.main(bench.Options(backends=["tcp"]))


def test_the_distributed_page_names_its_machine_date_and_the_backends_median_ratio(monkeypatch):
    bench = load_benchmark("distributed", monkeypatch)
    runs = [{"backend": "process", "fps": fps} for fps in (9000.0, 12000.0, 10000.0)]
    runs += [{"backend": "ray", "fps": fps} for fps in (5000.0, 4000.0, 6000.0)]
    text = bench.header(runs)
    assert f"on {bench.machine()}, {bench.time.strftime('%Y-%m-%d')}" in text
    assert "medians: Ray 5,000 / process 10,000 frames/s = 0.50x" in text
    assert "medians" not in bench.header(runs[:3]), "one backend: no ratio"


def test_benchmark_runs_import_the_code_of_the_tree_they_run_from(tmp_path):
    """An editable install maps ``rlpipe`` to the checkout it was installed from; a run that a
    benchmark starts imports the code of the benchmark's own tree (or a baseline's) instead."""
    from benchmarks._runs import with_code

    assert with_code({})["PYTHONPATH"] == str(ROOT)
    tree, elsewhere = tmp_path / "tree", tmp_path / "elsewhere"
    (tree / "rlpipe").mkdir(parents=True)
    (tree / "rlpipe" / "__init__.py").write_text("")
    elsewhere.mkdir()
    found = subprocess.run(
        [sys.executable, "-c", "import rlpipe; print(rlpipe.__file__)"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env=with_code(os.environ, tree),
        check=True,
    )
    assert found.stdout.strip() == str(tree / "rlpipe" / "__init__.py")
