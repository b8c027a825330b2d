"""A tiny `dtxd eval`: three controllers for a few seconds, a well-formed table, JSON and plots."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from dtxd.cli import main


def test_a_tiny_eval_writes_its_table_json_and_plots(small_model: Path, tmp_path: Path, capsys) -> None:
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(small_model, models / "dtxnet-3+.pt")
    out = tmp_path / "eval"
    args = ["eval", "--controllers", "type0,3+,oracle", "--targets", "constant", "--minutes", "0.15"]
    assert main([*args, "--models", str(models), "--out", str(out), "--oracle-samples", "32"]) == 0
    table = (out / "results.md").read_text().splitlines()
    assert table[0].startswith("| controller | targets | score |") and len(table) == 5
    assert [row.split(" | ")[0] for row in table[2:]] == ["| type0", "| 3+", "| oracle"]
    doc = json.loads((out / "results.json").read_text())
    assert doc["seed"] == 0 and doc["versions"]["torch"] and doc["oracle"]["samples"] == 32
    for r in doc["results"]:
        assert r["ticks"] > 60 and r["n_targets"] >= 4  # about 9 s at 15 Hz, a target every 2 s
        assert 0 <= r["precision"] <= 1 and 0 <= r["recall"] <= 1 and r["score"] >= 0
        assert r["latency_ms_p99"] >= r["latency_ms_p50"] > 0
        series = json.loads((out / "series.json").read_text())[f"{r['controller']}/constant"]
        assert len(series["measured"]) == len(series["target"]) == r["ticks"]
    type0, dtxnet, oracle = doc["results"]
    assert len(dtxnet["model_sha256"]) == 64 and oracle["model_sha256"] is None
    # The oracle plans with the true world: it must do better than random torque.
    assert oracle["score"] < type0["score"] and oracle["f1"] > type0["f1"]
    assert (out / "scores.png").stat().st_size > 5_000
    assert (out / "control-3+-constant.png").stat().st_size > 5_000
    assert (out / "frames-3+-constant.png").is_file() and (out / "control-oracle-constant.png").is_file()
    assert "| 3+ | constant |" in capsys.readouterr().out


def test_too_few_oracle_samples_are_refused_before_anything_runs(tmp_path: Path, capsys) -> None:
    args = ["eval", "--controllers", "type0,oracle", "--oracle-samples", "5", "--out", str(tmp_path / "eval")]
    assert main(args) == 2
    assert "oracle samples must be >= 12" in capsys.readouterr().err
    assert not (tmp_path / "eval" / "results.json").exists()
