"""`--rerun` for `dtxd eval` and `dtxd collect`: an .rrd of the run beside its outputs, read back with rerun's API."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dtxd.cli import main
from dtxd.dataset import open_run, raw_frames

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

MODELS = Path(__file__).parents[1] / "models"  # the shipped 3+ gives the silent arm its calibration
PANELS = ("/camera", "/dtxnet/silhouette", "/dtxnet/flow", "/joints/angle/shoulder", "/joints/angle/elbow")
TASK = ("/o/target", "/o/measured")


def test_a_lockstep_eval_records_each_run_into_its_out_folder(tmp_path: Path, capsys) -> None:
    from dtxd.view.readback import times  # rerun: imported by the worker that runs these only

    out = tmp_path / "eval"
    args = ["eval", "--lockstep", "--jobs", "1", "--controllers", "silent", "--targets", "constant,random"]
    assert main([*args, "--minutes", "0.05", "--models", str(MODELS), "--out", str(out), "--rerun"]) == 0
    for targets in ("constant", "random"):
        rrd = out / "rerun" / f"silent-{targets}-seed0.rrd"
        ticks = times(rrd, "tick")
        for entity in (*PANELS, *TASK, "/mode"):
            assert entity in ticks, f"{entity} missing from {rrd.name}: {sorted(ticks)}"
        assert len(ticks["/camera"]) == len(ticks["/o/measured"]) == 45  # 3 s at 15 Hz, every tick
        clock = times(rrd, "clock")["/o/measured"]  # the task's clock: simulated seconds, not wall time
        np.testing.assert_allclose(np.diff(clock), 1 / 15, atol=1e-6)
    err = capsys.readouterr().err
    assert "eval [2/2]" in err and "\r" not in err  # the runs' lines, and no bar off a terminal


def test_an_eval_of_several_runs_refuses_a_single_rrd_file(tmp_path: Path, capsys) -> None:
    args = ["eval", "--lockstep", "--controllers", "silent", "--seeds", "2", "--models", str(MODELS)]
    assert main([*args, "--out", str(tmp_path), "--rerun", str(tmp_path / "one.rrd")]) == 78
    assert "a file holds one run and this eval has 4" in capsys.readouterr().err


def test_a_lockstep_collection_records_beside_its_dataset(tmp_path: Path, capsys) -> None:
    from dtxd.view.readback import times  # rerun: imported by the worker that runs these only

    out = tmp_path / "babble.zarr"
    assert main(["collect", "--sim", "--lockstep", "--steps", "40", "--out", str(out), "--rerun"]) == 0
    rrd = tmp_path / "babble.rrd"
    assert capsys.readouterr().out.split() == [str(out), str(rrd)]
    ticks = times(rrd, "tick")
    for entity in PANELS:  # the camera workers hand the recording every frame and silhouette
        assert len(ticks[entity]) == 40, entity
    assert open_run(out).n_steps == 40
    assert len(raw_frames(out)[1]) == 1  # the dataset still keeps only every 75th frame
    assert "\r" not in capsys.readouterr().err  # no progress bar off a terminal


def test_a_rerun_path_that_is_a_plain_file_is_refused(tmp_path: Path, capsys) -> None:
    plain = tmp_path / "notes.txt"
    plain.write_text("x")
    args = ["collect", "--sim", "--lockstep", "--steps", "5", "--out", str(tmp_path / "r.zarr"), "--rerun", str(plain)]
    assert main(args) == 78
    assert f"--rerun {plain}: not a folder, nor a file ending in .rrd" in capsys.readouterr().err
