"""Wall time of the lockstep `dtxd eval` the issues ask for (5 seeds x 1 min, both targets), and of the oracle."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from dtxd.config import load
from dtxd.dtxnet.model import TYPES
from dtxd.experiments.eval_report import TARGETS
from dtxd.experiments.evaluate import evaluate
from dtxd.experiments.oracle import OracleConfig

# The set (silent, Type 0, the six types) plus the default controller: an upper bound.
CONTROLLERS = ["silent", "type0", *TYPES, "default"]
MODELS = Path("models")


def _timed(controllers: list[str], minutes: float, seeds: list[int], jobs: int, out: Path) -> float:
    started = time.monotonic()
    evaluate(
        load(MODELS / "sim.toml"), controllers, list(TARGETS), minutes, seeds, out, MODELS, OracleConfig(), True, jobs
    )
    return time.monotonic() - started


def run(quick: bool = False, out: Path | None = None) -> dict:
    """The two wall times, measured: `--quick` shortens the runs to 3 s and 1 seed.

    With `out` the evals stay there (the controllers in `out`, the oracle in `out/oracle`), as
    `docs/results` is made.
    """
    minutes, seeds = (0.05, [0]) if quick else (1.0, list(range(5)))
    jobs = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as scratch:
        folder = out or Path(scratch)
        controllers_s = _timed(CONTROLLERS, minutes, seeds, jobs, folder)
        oracle_s = _timed(["oracle"], minutes, seeds, jobs, folder / "oracle")
    return {
        "command": f"dtxd eval --lockstep --jobs {jobs} --seeds {len(seeds)} --minutes {minutes:g}",
        "controllers": CONTROLLERS,
        "controllers_wall_s": controllers_s,
        "oracle_wall_s": oracle_s,
        "oracle_samples": OracleConfig().samples,
        "jobs": jobs,
        "targets": {"controllers_wall_s_max": 600, "oracle_wall_s_max": 900},
    }
