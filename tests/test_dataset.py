"""Datasets: round trip, and errors that name the problem for corrupt or foreign data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dtxd.dataset import DatasetError, DatasetWriter, Step, open_run, raw_frames

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def _step(i: int) -> Step:
    return Step(
        time=i / 15,
        angle=np.array([i, -i], float),
        velocity=np.ones(2),
        torque=np.full(2, 0.1),
        command=np.full(2, 0.2),
        image=np.full((64, 64), i % 2, np.uint8),
        flow=np.zeros((2, 64, 64)),
        o=0.0,
        v=0.001 * i,
    )


def _write(path: Path, steps: int, flush: bool = True) -> DatasetWriter:
    writer = DatasetWriter(path, {"seed": 3, "config": {"a": [1, 2]}}, np.zeros((480, 640, 3), np.uint8))
    for i in range(steps):
        writer.append(_step(i), raw_frame=np.full((480, 640, 3), i, np.uint8) if i % 10 == 0 else None)
    if flush:
        writer.close()
    else:
        writer.wait()  # what a kill would leave: the whole seconds on disk, the rest queued
    return writer


def test_a_run_reads_back_as_written(tmp_path: Path) -> None:
    _write(tmp_path / "r.zarr", 40)
    run = open_run(tmp_path / "r.zarr")
    assert run.n_steps == 40 and run.attrs["seed"] == 3 and run.attrs["config"] == {"a": [1, 2]}
    np.testing.assert_allclose(run.arrays["angle"][7], [7, -7])
    assert run.joint_state.shape == (40, 6)
    frames, index = raw_frames(tmp_path / "r.zarr")
    assert list(index) == [0, 10, 20, 30] and frames[2, 0, 0, 0] == 20


def test_steps_not_yet_flushed_are_not_part_of_the_run(tmp_path: Path) -> None:
    _write(tmp_path / "r.zarr", 40, flush=False)  # a killed writer: 30 flushed, 10 queued
    run = open_run(tmp_path / "r.zarr")
    assert run.n_steps == 30
    assert list(raw_frames(tmp_path / "r.zarr")[1]) == [0, 10, 20]


def test_an_existing_path_is_not_overwritten(tmp_path: Path) -> None:
    _write(tmp_path / "r.zarr", 15)
    with pytest.raises(DatasetError, match="exists already"):
        _write(tmp_path / "r.zarr", 15)
    assert open_run(tmp_path / "r.zarr").n_steps == 15


def test_a_missing_path_is_named(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no dataset at"):
        open_run(tmp_path / "nothing.zarr")


def test_a_foreign_zarr_group_is_refused(tmp_path: Path) -> None:
    _write(tmp_path / "r.zarr", 15)
    meta = tmp_path / "r.zarr" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["format"] = "someone-else"
    meta.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="not a dtxd dataset"):
        open_run(tmp_path / "r.zarr")


def test_a_missing_array_is_named(tmp_path: Path) -> None:
    _write(tmp_path / "r.zarr", 15)
    shutil.rmtree(tmp_path / "r.zarr" / "flow")
    with pytest.raises(DatasetError, match="'flow'"):
        open_run(tmp_path / "r.zarr")


def test_a_corrupt_chunk_is_named(tmp_path: Path) -> None:
    _write(tmp_path / "r.zarr", 15)
    chunk = next((tmp_path / "r.zarr" / "image" / "c").rglob("*"), None)
    while chunk is not None and chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="'image' cannot be read"):
        open_run(tmp_path / "r.zarr")


def test_a_directory_that_is_not_zarr_is_named(tmp_path: Path) -> None:
    (tmp_path / "x.zarr").mkdir()
    (tmp_path / "x.zarr" / "zarr.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not a readable Zarr dataset"):
        open_run(tmp_path / "x.zarr")
