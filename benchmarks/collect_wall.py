"""Wall time of `dtxd collect --sim --lockstep --steps 4500` (the paper's 5 min of babbling), rendering included."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from dtxd.config import Config
from dtxd.offline.collect import collect
from dtxd.offline.dataset import open_run


def run(quick: bool = False) -> dict:
    """Seconds for the 4500 steps (450 with `--quick`), and the speed-up over real time."""
    steps = 450 if quick else 4500
    with tempfile.TemporaryDirectory() as out:
        started = time.monotonic()
        path = collect(Config(), Path(out) / "babble.zarr", sim=True, steps=steps, lockstep=True)
        wall = time.monotonic() - started
        written = open_run(path).n_steps
    real = steps / Config().collect.rate
    return {
        "steps": steps,
        "steps_written": written,
        "wall_s": wall,
        "times_real_time": real / wall,
        "targets": {"wall_s_max_for_4500": 30.0, "times_real_time_min": 10.0},
    }
