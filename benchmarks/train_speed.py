"""Training throughput of each DTXNET type (windows/s) on this machine's CPU.

It trains each type for a few batches on windows cut from a twin run (a shipped-size run when
one exists under data/, else a short one collected on the spot), and reports the wall time
of the full 100-epoch 3+ run from models/report.json when the shipped models carry it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from dtxd.dataset import open_run
from dtxd.dtxnet.data import split_windows
from dtxd.dtxnet.model import TYPES, DTXNet, DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, compute_losses
from dtxd.perception.task import SoundCalibration

RUN = Path("data/babble-sim-seed0.zarr")
REPORT = Path("models/report.json")
BATCHES, QUICK_BATCHES = 20, 3


def _run_path() -> Path:
    if RUN.exists():
        return RUN
    from dtxd.config import Config
    from dtxd.offline.collect import collect

    path = Path("data/bench-short.zarr")
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        collect(Config(), path, sim=True, steps=300)
    return path


def run(quick: bool = False) -> dict:
    """Windows per second of training (forward, backward, Adam step) per type, batch 64."""
    cfg = TrainConfig()
    torch.set_num_threads(cfg.threads)
    runs = [open_run(_run_path())]
    windows = split_windows(runs, cfg.T_train, SoundCalibration(0.004, 0.08), cfg.train_fraction)
    rng = np.random.default_rng(0)
    batches = QUICK_BATCHES if quick else BATCHES
    out = {"batch_size": cfg.batch_size, "batches": batches, "dataset": str(runs[0].path), "threads": cfg.threads}
    for kind in TYPES:
        model = DTXNet(DTXNetConfig(type=kind))
        opt = torch.optim.Adam(model.parameters())
        starts = [rng.choice(windows.train, cfg.batch_size) for _ in range(batches + 1)]
        for k, chunk in enumerate(starts):
            if k == 1:  # the first batch warms up the allocator
                t0 = time.perf_counter()
            b = windows.batch(chunk)
            loss, _ = compute_losses(model(b["joints"], b["image"], b["u"]), b, cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
        out[f"windows_per_s_{kind}"] = batches * cfg.batch_size / (time.perf_counter() - t0)
    if REPORT.exists():
        shipped = json.loads(REPORT.read_text())["types"].get("3+", {})
        out["full_3plus_run_s"] = shipped.get("train_seconds")
        out["full_3plus_windows_per_s"] = shipped.get("windows_per_second")
    out["targets"] = {"full_3plus_run_s_max": 900.0}
    return out
