"""python -m rlpipe.plot draws learning curves from run directories."""

import pytest

from rlpipe.plot import best_evaluation, main, plot, read_metrics


def _run(tmp_path, name, rows):
    run = tmp_path / name
    run.mkdir()
    lines = ["frames,wall_time_s,key,value"] + [",".join(map(str, r)) for r in rows]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    return run


def test_plot_two_runs(tmp_path):
    a = _run(
        tmp_path, "a", [(100, 1.0, "eval/return_mean", 10.0), (200, 2.0, "eval/return_mean", 20.0)]
    )
    b = _run(tmp_path, "b", [(100, 1.5, "eval/return_mean", 5.0)])
    assert read_metrics(a)["eval/return_mean"] == [(100.0, 1.0, 10.0), (200.0, 2.0, 20.0)]
    out = plot([a, b], keys=("eval/return_mean",), out=tmp_path / "c.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_inputs_are_named(tmp_path, capsys):
    a = _run(tmp_path, "a", [(100, 1.0, "eval/return_mean", 10.0)])
    with pytest.raises(
        ValueError, match=r"no run has metric\(s\) \['loss/x'\]; known: eval/return_mean"
    ):
        plot([a], keys=("loss/x",), out=tmp_path / "c.png")
    with pytest.raises(ValueError, match=r"no metrics\.csv"):
        plot([tmp_path], out=tmp_path / "c.png")
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "c.png")]) == 2
    assert "no metrics.csv" in capsys.readouterr().err


def test_the_best_evaluation_is_marked(tmp_path):
    rows = [(100, 1.0, "eval/return_mean", 10.0), (200, 2.0, "eval/return_mean", 30.0)]
    rows += [(300, 3.0, "eval/return_mean", 30.0), (300, 3.0, "train/episode_return", 99.0)]
    a = _run(tmp_path, "a", rows)
    assert best_evaluation(read_metrics(a)) == (200.0, 2.0, 30.0)
    assert best_evaluation({"train/episode_return": [(1.0, 1.0, 5.0)]}) is None


def test_torchrl_csv_logger_keeps_no_wall_time_so_metrics_csv_is_ours(tmp_path):
    from torchrl.record.loggers import CSVLogger

    logger = CSVLogger(exp_name="run", log_dir=str(tmp_path))
    logger.log_scalar("eval/return_mean", 3.5, step=128)
    logger.close()
    files = [p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()]
    assert files == ["run/scalars/eval/return_mean.csv"]
    assert (tmp_path / files[0]).read_text().split() == ["128,3.5"], "step and value only"


def test_a_torchrl_logger_gets_every_metric_beside_metrics_csv(tmp_path, monkeypatch):
    from rlpipe import config, logs

    seen = []

    class Recording:
        def __init__(self, exp_name, log_dir):
            seen.append(("created", exp_name, log_dir))

        def log_scalar(self, name, value, step=None):
            seen.append((name, value, step))

        def close(self):
            seen.append(("closed",))

    monkeypatch.setattr(logs, "TensorboardLogger", Recording)
    cfg = config.CommonOptions(env="maze", logger="tensorboard", log_dir=tmp_path)
    run = logs.Run("test", cfg, total=10)
    run.log(128, {"loss/policy": 0.5, "eval/return_mean": 3.0})
    run.finish({})
    assert seen == [
        ("created", "tensorboard", str(tmp_path)),
        ("loss/policy", 0.5, 128),
        ("eval/return_mean", 3.0, 128),
        ("closed",),
    ]
    assert [v for _, _, v in read_metrics(tmp_path)["eval/return_mean"]] == [3.0]
