"""A lockstep collection's camera rendered in worker processes gives the frames the loop would render."""

from __future__ import annotations

import dataclasses
import multiprocessing
from pathlib import Path

import numpy as np
import pytest

from dtxd.config import Config
from dtxd.dataset import open_run, raw_frames
from dtxd.offline.collect import collect
from dtxd.offline.frames import AHEAD

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def _collect(tmp_path: Path, workers: int, steps: int = 40) -> Path:
    cfg = Config()
    cfg = dataclasses.replace(cfg, collect=dataclasses.replace(cfg.collect, camera_workers=workers, raw_every=10))
    return collect(cfg, tmp_path / f"workers-{workers}.zarr", sim=True, steps=steps, lockstep=True)


def test_camera_workers_record_the_loops_own_frames(tmp_path: Path) -> None:
    inline, deferred = open_run(_collect(tmp_path, 0)), open_run(_collect(tmp_path, 2))
    assert inline.n_steps == deferred.n_steps == 40
    assert inline.arrays["image"].sum() > 0  # the arm is in view: the comparison means something
    assert np.abs(inline.arrays["flow"]).max() > 0  # and it moves
    for name, values in inline.arrays.items():
        np.testing.assert_array_equal(deferred.arrays[name], values, err_msg=name)
    frames, index = raw_frames(deferred.path)
    inline_frames, inline_index = raw_frames(inline.path)
    np.testing.assert_array_equal(index, [0, 10, 20, 30])
    np.testing.assert_array_equal(index, inline_index)
    np.testing.assert_array_equal(frames, inline_frames)


def test_a_collection_of_one_block_renders_in_one_worker(tmp_path: Path) -> None:
    alive: list[int] = []  # the render workers alive at each tick

    def count(done: int, total: int, counters: dict) -> None:
        alive.append(len(multiprocessing.active_children()))

    collect(Config(), tmp_path / "short.zarr", sim=True, steps=5, lockstep=True, progress=count)
    assert Config().collect.camera_workers == 2 and alive == [1] * 5


def test_camera_workers_must_be_a_small_count() -> None:
    with pytest.raises(ValueError, match=r"camera_workers must be in 0\.\.16, got 17"):
        dataclasses.replace(Config().collect, camera_workers=17)


def test_a_dead_render_worker_ends_the_collection_with_an_error(tmp_path: Path) -> None:
    def kill_a_worker(done: int, total: int, counters: dict) -> None:
        if done == 150:  # past AHEAD: the first frames are in the dataset
            multiprocessing.active_children()[0].kill()

    out = tmp_path / "killed.zarr"
    with pytest.raises(RuntimeError, match="a camera render worker failed"):
        collect(Config(), out, sim=True, steps=200, lockstep=True, progress=kill_a_worker)
    run = open_run(out)  # what came back before the failure is a whole, readable dataset
    assert 150 - AHEAD <= run.n_steps < 150
