"""Latency of one DTXNET control step (steps a-f) with the paper's settings, shipped 3+ model."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.control import ControlConfig, DTXNetController

MODEL = Path("models/dtxnet-3+.pt")
STEPS, QUICK_STEPS = 1000, 30


def run(quick: bool = False) -> dict:
    """Median and p99 (ms) of DTXNetController.step with N1 = N2 = 5, T = 8, one torch thread."""
    torch.set_num_threads(1)  # as the daemon runs it
    ck = Checkpoint(MODEL)
    ctl = DTXNetController(ck, ControlConfig())
    rng = np.random.default_rng(0)
    n = QUICK_STEPS if quick else STEPS
    ms = []
    for k in range(n + 20):
        joints = ck.normalisation.invert(rng.normal(size=6).astype(np.float32))
        image = rng.random((3, 64, 64), dtype=np.float32)
        target = np.zeros(8)
        target[k % 8] = 1.0
        t = time.perf_counter()
        ctl.step(joints, image, target)
        if k >= 20:  # warmed up
            ms.append((time.perf_counter() - t) * 1e3)
    return {
        "model": str(MODEL),
        "type": ck.type,
        "steps": n,
        "torch_threads": 1,
        "step_ms_median": float(np.median(ms)),
        "step_ms_p99": float(np.percentile(ms, 99)),
        "targets": {"step_ms_p99_max": 5.0},
    }
