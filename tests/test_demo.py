"""`dtxd demo`: the twin's scripted swing, its strikes, sound and PNGs."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np

from dtxd.cli import main
from dtxd.experiments.demo import STRIKE_TORQUES, run_demo
from dtxd.sim.world import World


def test_each_strike_is_louder_than_the_last() -> None:
    world = World(seed=0)
    ticks, frames = run_demo(world, render=False)
    assert not frames
    per_strike = np.array_split(np.array([t.band_peak for t in ticks]), len(STRIKE_TORQUES))
    loudest = [p.max() for p in per_strike]
    assert all(b > a for a, b in itertools.pairwise(loudest)), loudest
    assert loudest[0] > world.params.sound.detection_threshold


def test_dtxd_demo_prints_strikes_and_saves_the_camera_strip(tmp_path: Path, capsys) -> None:
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "band peak" in out.out
    strip = cv2.imread(str(tmp_path / "camera_strip.png"))
    assert strip.shape == (480, 1600, 3)
    assert (strip.max(axis=2) > 150).sum() > 5000  # the arm is in the frames
    assert (tmp_path / "sound.png").stat().st_size > 10_000


def test_a_run_without_its_model_names_the_missing_checkpoint(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[daemon]\nmodel = "{tmp_path / "none.pt"}"\n')
    assert main(["--config", str(cfg), "run", "--sim"]) == 65  # EX_DATAERR: no checkpoint there
    assert "no checkpoint at" in capsys.readouterr().err
