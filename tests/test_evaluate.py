"""A tiny `dtxd eval`: three controllers for a few seconds, a well-formed table, JSON and plots."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dtxd.cli import main


@pytest.mark.slow
@pytest.mark.batch
def test_a_tiny_lockstep_eval_over_two_seeds_writes_its_table_json_and_plots(
    small_model: Path, tmp_path: Path, capsys
) -> None:
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(small_model, models / "dtxnet-3+.pt")
    out = tmp_path / "eval"
    args = ["eval", "--lockstep", "--controllers", "silent,type0,3+,oracle", "--targets", "constant"]
    args += ["--minutes", "0.15", "--seeds", "2", "--models", str(models), "--out", str(out), "--oracle-samples", "12"]
    assert main(args) == 0
    table = (out / "results.md").read_text().splitlines()
    assert table[0].startswith("| controller | targets | seeds | score |") and len(table) == 6
    assert [row.split(" | ")[0] for row in table[2:]] == ["| silent", "| type0", "| 3+", "| oracle"]
    assert " ± " in table[2]  # mean and spread over the seeds
    doc = json.loads((out / "results.json").read_text())
    assert doc["seeds"] == [0, 1] and doc["clock"] == "lockstep" and doc["versions"]["torch"]
    assert len(doc["results"]) == 8 and len(doc["summary"]) == 4
    for r in doc["results"]:
        assert r["ticks"] == 135 and r["n_targets"] >= 4  # 9 s at 15 Hz, a target every 2 s
        assert 0 <= r["precision"] <= 1 and 0 <= r["recall"] <= 1 and r["score"] >= 0
        series = json.loads((out / "series.json").read_text())[f"{r['controller']}/constant/{r['seed']}"]
        assert len(series["measured"]) == len(series["target"]) == r["ticks"]
    by = {(r["controller"], r["seed"]): r for r in doc["results"]}
    silent = by["silent", 0]
    assert silent["n_hits"] == 0 and silent["score"] == pytest.approx(10 * silent["n_targets"] / silent["ticks"])
    assert len(by["3+", 0]["model_sha256"]) == 64 and by["oracle", 0]["model_sha256"] is None
    for seed in (0, 1):  # the oracle plans with the true world: it must beat both baselines
        assert by["oracle", seed]["score"] < min(by["type0", seed]["score"], by["silent", seed]["score"])
        assert by["oracle", seed]["f1"] > by["type0", seed]["f1"]
    assert (out / "scores.png").stat().st_size > 5_000
    assert (out / "control-3+-constant.png").stat().st_size > 5_000
    assert (out / "frames-3+-constant.png").is_file() and (out / "control-oracle-constant.png").is_file()
    assert "| 3+ | constant | 2 |" in capsys.readouterr().out


@pytest.mark.batch
def test_lockstep_runs_are_deterministic_per_seed(small_model: Path) -> None:
    from dtxd.config import Config
    from dtxd.experiments.evaluate import run_lockstep, tick_series
    from dtxd.perception.task import SoundCalibration

    cal = SoundCalibration(0.05, 0.2)
    models = small_model.parent
    runs = [run_lockstep(Config(), "3+", "random", 3.0, 4, models, cal, None, None) for _ in range(2)]
    a, b = (tick_series(r) for r in runs)
    for key in ("target", "measured", "predicted"):
        np.testing.assert_array_equal(a[key], b[key])
    assert [r.command for r in runs[0]] == [r.command for r in runs[1]]
    other = tick_series(run_lockstep(Config(), "3+", "random", 3.0, 5, models, cal, None, None))
    assert not np.array_equal(a["target"], other["target"])


@pytest.mark.slow
def test_a_real_time_eval_runs_the_daemon_through_the_drivers(small_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    args = ["eval", "--controllers", "type0", "--targets", "constant", "--minutes", "0.1"]
    assert main([*args, "--models", str(small_model.parent), "--out", str(out)]) == 0
    (r,) = json.loads((out / "results.json").read_text())["results"]
    assert r["clock"] == "real time" and r["ticks"] > 0.9 * 90 and r["controller"] == "type0"  # 6 s at 15 Hz


def test_the_oracle_needs_lockstep(tmp_path: Path, capsys) -> None:
    assert main(["eval", "--controllers", "oracle", "--out", str(tmp_path / "eval")]) == 78
    assert "--lockstep" in capsys.readouterr().err


def test_too_few_oracle_samples_are_refused_before_anything_runs(tmp_path: Path, capsys) -> None:
    args = ["eval", "--controllers", "type0,oracle", "--oracle-samples", "5", "--out", str(tmp_path / "eval")]
    assert main(args) == 78
    assert "oracle samples must be >= 12" in capsys.readouterr().err
    assert not (tmp_path / "eval" / "results.json").exists()
