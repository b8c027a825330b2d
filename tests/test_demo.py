"""`dtxd --sim` (the twin's scripted swing until the daemon lands): strikes, sound and PNGs."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np

from dtxd.cli import main
from dtxd.demo import STRIKE_TORQUES, run_demo
from sim.world import World


def test_each_strike_is_louder_than_the_last() -> None:
    world = World(seed=0)
    ticks, frames = run_demo(world, render=False)
    assert not frames
    per_strike = np.array_split(np.array([t.band_peak for t in ticks]), len(STRIKE_TORQUES))
    loudest = [p.max() for p in per_strike]
    assert all(b > a for a, b in itertools.pairwise(loudest)), loudest
    assert loudest[0] > world.params.sound.detection_threshold


def test_dtxd_sim_prints_strikes_and_saves_the_camera_strip(tmp_path: Path, capsys) -> None:
    assert main(["--sim", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "not built yet" in out.err  # it says honestly what it runs
    assert "band peak" in out.out
    strip = cv2.imread(str(tmp_path / "camera_strip.png"))
    assert strip.shape == (480, 1600, 3)
    assert (strip.max(axis=2) > 150).sum() > 5000  # the arm is in the frames
    assert (tmp_path / "sound.png").stat().st_size > 10_000


def test_real_hardware_run_is_refused_with_a_reason(capsys) -> None:
    assert main(["run"]) == 2
    assert "--sim" in capsys.readouterr().err
