"""Wall time of `dtxd collect --sim --lockstep --steps 4500` (the paper's 5 min of babbling), rendering included."""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

from dtxd.config import Config
from dtxd.dataset import open_run
from dtxd.offline.collect import collect


def _collect(steps: int, camera_workers: int) -> tuple[float, int]:
    cfg = Config()
    cfg = dataclasses.replace(cfg, collect=dataclasses.replace(cfg.collect, camera_workers=camera_workers))
    with tempfile.TemporaryDirectory() as out:
        started = time.monotonic()
        path = collect(cfg, Path(out) / "babble.zarr", sim=True, steps=steps, lockstep=True)
        return time.monotonic() - started, open_run(path).n_steps


def run(quick: bool = False) -> dict:
    """Seconds for the 4500 steps (450 with `--quick`) with the default camera workers and in the loop."""
    steps = 450 if quick else 4500
    workers = Config().collect.camera_workers
    wall, written = _collect(steps, workers)
    inline, _ = _collect(steps, 0)
    real = steps / Config().collect.rate
    return {
        "steps": steps,
        "steps_written": written,
        "camera_workers": workers,
        "wall_s": wall,
        "times_real_time": real / wall,
        "camera_in_the_loop_wall_s": inline,
        "targets": {"wall_s_max_for_4500": 30.0, "times_real_time_min": 10.0},
    }
