"""Wall time of `dtxd eval`: a daemon controller and the oracle, and the full evaluation's estimate."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from dtxd.config import Config
from dtxd.evaluate import CONTROLLERS, TARGETS, evaluate
from dtxd.oracle import OracleConfig

MINUTES, QUICK_MINUTES = 0.5, 0.05


def run(quick: bool = False) -> dict:
    """Seconds per control minute of Type 3+ (real time, through the daemon) and of the oracle (lockstep)."""
    minutes = QUICK_MINUTES if quick else MINUTES
    oracle = OracleConfig()
    with tempfile.TemporaryDirectory() as out:
        started = time.monotonic()
        results = evaluate(Config(), ["3+", "oracle"], ["constant"], minutes, 0, Path(out), Path("models"), oracle)
        total = time.monotonic() - started
    per_minute = {r["controller"]: r["wall_s"] / minutes for r in results}
    daemons = len(CONTROLLERS) - 1  # every controller but the oracle runs the daemon in real time
    return {
        "minutes_per_run": minutes,
        "oracle_samples": oracle.samples,
        "wall_s": total,
        "daemon_run_s_per_minute": per_minute["3+"],
        "oracle_s_per_minute": per_minute["oracle"],
        "oracle_ms_per_tick_median": results[1]["latency_ms_p50"],
        "full_eval_estimate_s": len(TARGETS) * (daemons * per_minute["3+"] + per_minute["oracle"]),
    }
