"""benchmarks/update.py on a few steps: both cases, the baseline ratio, the floor, the files."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_update_benchmark_times_both_steps_against_a_baseline(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_update", ROOT / "benchmarks" / "update.py")
    update = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_update", update)  # its dataclasses look it up
    spec.loader.exec_module(update)
    results = update.main(update.Options(baseline="HEAD", repeats=2, blocks=1, out_dir=tmp_path))
    assert [r["what"].split(" ")[0] for r in results] == ["A3C", "PPO"]
    for r in results:
        assert set(r["whole_ms"]) == {"rlpipe", "baseline"}
        assert all(v > 0 for v in [*r["whole_ms"].values(), *r["parts_ms"].values()])
        assert r["plain_torch_ms"] > 0
    text = (tmp_path / "update.md").read_text()
    assert "losses.py, estimators.py at HEAD ms" in text and text.count("x |") == 2
    saved = json.loads((tmp_path / "update.json").read_text())
    assert saved["options"]["baseline"] == "HEAD" and len(saved["results"]) == 2
