"""Wall time of `dtxd eval`: each controller in lockstep and the 3+ in real time, and the estimates of a full eval."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from dtxd.config import Config
from dtxd.dtxnet.model import TYPES
from dtxd.experiments.eval_report import TARGETS
from dtxd.experiments.evaluate import evaluate
from dtxd.experiments.oracle import OracleConfig

MINUTES, QUICK_MINUTES = 0.5, 0.05
SEEDS = 5  # the eval the issues ask for: --lockstep --seeds 5 --minutes 1


def run(quick: bool = False) -> dict:
    """Seconds per control minute of every controller in lockstep, and of the 3+ through the daemon in real time."""
    minutes = QUICK_MINUTES if quick else MINUTES
    controllers = ["silent", "type0", "3+", "oracle"] if quick else ["silent", "type0", *TYPES, "oracle"]
    oracle = OracleConfig()
    with tempfile.TemporaryDirectory() as out:
        started = time.monotonic()
        lockstep = evaluate(
            Config(), controllers, ["constant"], minutes, [0], Path(out) / "l", Path("models"), oracle, lockstep=True
        )
        realtime = evaluate(Config(), ["3+"], ["constant"], minutes, [0], Path(out) / "r", Path("models"))
        total = time.monotonic() - started
    per_minute = {r["controller"]: r["wall_s"] / minutes for r in lockstep}
    learned = [c for c in per_minute if c != "oracle"]
    runs = SEEDS * len(TARGETS)  # 1-min runs per controller in the full eval
    return {
        "minutes_per_run": minutes,
        "oracle_samples": oracle.samples,
        "wall_s": total,
        "lockstep_s_per_control_minute": per_minute,
        "realtime_3+_s_per_control_minute": realtime[0]["wall_s"] / minutes,
        "oracle_ms_per_tick_median": next(r["latency_ms_p50"] for r in lockstep if r["controller"] == "oracle"),
        "full_lockstep_eval_without_oracle_estimate_s": runs * sum(per_minute[c] for c in learned),
        "oracle_5_seeds_estimate_s": runs * per_minute["oracle"],
        "estimate_covers": [*learned, "oracle"],
        "targets": {"full_lockstep_eval_without_oracle_estimate_s_max": 600, "oracle_5_seeds_estimate_s_max": 900},
    }
