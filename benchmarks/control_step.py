"""Latency of one DTXNET control step (steps a-f) with the paper's settings: the shipped 3+ and the default.

Each model is planned by both engines of DTXNetController, "torch" (the modules and
torch.autograd, the code before issue 35) and "numpy" (the same sums in NumPy with BPTT by
hand), interleaved tick by tick in one process, so that both see the same load.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.control import ControlConfig, DTXNetController

MODELS = {"3+": Path("models/dtxnet-3+.pt"), "default": Path("models/default/dtxnet-1-.pt")}
STEPS, QUICK_STEPS, WARM = 1000, 30, 20
ENGINES = ("torch", "numpy")


def _one(path: Path, n: int) -> dict:
    ck = Checkpoint(path)
    m = ck.model.config
    ctl = {e: DTXNetController(ck, ControlConfig(), engine=e) for e in ENGINES}
    rng = np.random.default_rng(0)
    ms: dict[str, list[float]] = {e: [] for e in ENGINES}
    worst = 0.0
    for k in range(n + WARM):
        joints = ck.normalisation.invert(rng.normal(size=6).astype(np.float32))
        image = rng.random((3, 64, 64), dtype=np.float32) if m.uses_image else None
        target = np.zeros(8)
        target[k % 8] = 1.0
        sent = {}
        for e in ENGINES if k % 2 else ENGINES[::-1]:  # who goes first alternates
            t = time.perf_counter()
            sent[e] = ctl[e].step(joints, image, target).u_send
            if k >= WARM:
                ms[e].append((time.perf_counter() - t) * 1e3)
        worst = max(worst, float(np.abs(sent["numpy"] - sent["torch"]).max()))
        ctl["numpy"]._np_previous = ctl["torch"]._previous.numpy().copy()  # one plan to go on from (a float tie)
    out: dict = {"model": str(path), "type": ck.type, "steps": n}
    for e in ENGINES:
        out[f"{e}_step_ms_median"] = float(np.median(ms[e]))
        out[f"{e}_step_ms_p99"] = float(np.percentile(ms[e], 99))
    out["p99_ratio"] = out["numpy_step_ms_p99"] / out["torch_step_ms_p99"]
    out["median_ratio"] = out["numpy_step_ms_median"] / out["torch_step_ms_median"]
    out["u_send_max_diff"] = worst
    return out


def run(quick: bool = False) -> dict:
    """Median and p99 (ms) of DTXNetController.step with N1 = N2 = 5, T = 8, one torch thread, per engine."""
    torch.set_num_threads(1)  # as the daemon runs it
    n = QUICK_STEPS if quick else STEPS
    per = {name: _one(path, n) for name, path in MODELS.items()}
    shipped = per["3+"]
    return {
        "model": shipped["model"],
        "type": shipped["type"],
        "steps": n,
        "torch_threads": 1,
        "engine": "numpy",
        "step_ms_median": shipped["numpy_step_ms_median"],
        "step_ms_p99": shipped["numpy_step_ms_p99"],
        "models": per,
        "targets": {"step_ms_p99_max": 5.0, "p99_ratio_max": 0.25},
    }
