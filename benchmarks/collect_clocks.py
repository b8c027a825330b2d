"""Does a lockstep collection train like a real-time one? The same babbling on both clocks, trained and cross-scored.

One seed's 4500 steps of babbling are collected through the drivers on the twins in real
time and on the world in lockstep, and a second seed in lockstep as the control: what a
different run of the same clock costs. Each run is described (hits per minute, o, where the
arm went, gaps) and trains a 1-; each model is then scored on the validation windows (the last
20 %) of every run. If the clocks give the same data, a real-time model scores on a lockstep
run as a model from another lockstep run does, and the other way round.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dtxd.config import Config, load
from dtxd.dataset import Run, open_run
from dtxd.dtxnet.config import TrainConfig
from dtxd.dtxnet.data import Windows, split_windows
from dtxd.dtxnet.model import DTXNet, DTXNetConfig
from dtxd.dtxnet.train import evaluate, train
from dtxd.offline.collect import collect
from dtxd.perception.task import SoundCalibration, onsets

RUNS = (("real_time", False, 0), ("lockstep", True, 0), ("lockstep_next_seed", True, 1))  # name, lockstep, seed +
TYPES = ("1-",)  # an image type trains 6-10x slower: 3+ took 50 min under load


def _describe(run: Run, calibration: SoundCalibration, rate: float) -> dict:
    """What the babbling did: hits, loudness, the arm's range and speed, steps lost."""
    a = run.arrays
    o = calibration.task_state(a["v"])
    first = onsets(o)  # the ticks where a hit begins
    minutes = run.n_steps / rate / 60.0
    dt = np.diff(a["time"])
    return {
        "steps": run.n_steps,
        "hits_per_min": len(first) / minutes,
        "o_mean": float(o.mean()),
        "o_p99": float(np.percentile(o, 99)),
        "angle_mean": a["angle"].mean(axis=0).tolist(),
        "angle_std": a["angle"].std(axis=0).tolist(),
        "speed_std": a["velocity"].std(axis=0).tolist(),
        "mask_area_mean": float(a["image"].mean() * a["image"].shape[1] * a["image"].shape[2]),
        "gaps": int(np.sum(dt > 1.5 / rate)),
        # where the arm is when o rises: a later-heard drum rises after the arm has slowed
        "shoulder_speed_at_onset_rad_s": float(np.abs(a["velocity"][first, 0]).mean()),
        "shoulder_angle_at_onset_rad": float(a["angle"][first, 0].mean()),
    }


def _scored_with(windows: Windows, model_windows: Windows) -> Windows:
    """`windows` with their joints normalised as the model's training data were."""
    raw = windows.normalisation.invert(windows.joints.numpy())
    joints = model_windows.normalisation.apply(raw).astype(np.float32)
    norm = model_windows.normalisation
    return dataclasses.replace(windows, joints=windows.joints.new_tensor(joints), normalisation=norm)


def _train_and_cross_score(runs: dict[str, Run], cfg: TrainConfig, calibration: SoundCalibration) -> dict:
    windows = {name: split_windows([run], cfg.T_train, calibration, cfg.train_fraction) for name, run in runs.items()}
    scores: dict[str, dict] = {}
    for kind in TYPES:
        for trained_on, w in windows.items():
            model: DTXNet = train(DTXNetConfig(type=kind), w, cfg).model
            scores.setdefault(kind, {})[trained_on] = {
                scored_on: evaluate(model, _scored_with(other, w), other.val, cfg).L_o
                for scored_on, other in windows.items()
            }
            print(f"collect_clocks: {kind} on {trained_on}: val L_o {scores[kind][trained_on]}", file=sys.stderr)
    return scores


def run(quick: bool = False) -> dict:
    """The three collections (450 steps and 2 epochs with `--quick`), their description and the cross-scored val L_o."""
    cfg: Config = load(Path("models/sim.toml"))
    calibration = cfg.sound.calibration()
    steps = 450 if quick else cfg.collect.steps
    train_cfg = dataclasses.replace(cfg.train, epochs=2) if quick else cfg.train
    walls, runs = {}, {}
    with tempfile.TemporaryDirectory() as out:
        for name, lockstep, seed in RUNS:
            started = time.monotonic()
            c = dataclasses.replace(cfg, collect=dataclasses.replace(cfg.collect, seed=cfg.collect.seed + seed))
            path = collect(c, Path(out) / f"{name}.zarr", sim=True, steps=steps, lockstep=lockstep)
            walls[name] = time.monotonic() - started
            runs[name] = open_run(path)
        scores = _train_and_cross_score(runs, train_cfg, calibration)
    rate = cfg.collect.rate
    return {
        "steps": steps,
        "seed": cfg.collect.seed,
        "epochs": train_cfg.epochs,
        "collect_wall_s": walls,
        "runs": {name: _describe(r, calibration, rate) for name, r in runs.items()},
        "val_L_o": scores,  # type -> trained on -> scored on
        "lockstep_delay_s": cfg.sound.lockstep_delay,
        "note": "val L_o of each model on the validation windows (the last 20 %) of each run",
    }
