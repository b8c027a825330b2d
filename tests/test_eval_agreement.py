"""The two clocks agree: a controller scores the same in lockstep as through the drivers in real time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dtxd.config import load
from dtxd.experiments.evaluate import run_one
from tests.support import realtime_eval

SECONDS = 30.0
SEEDS = range(5)
MODELS = Path(__file__).resolve().parents[1] / "models"
CONTROLLERS = ["type0", "default"]  # default: 1- under the ready planner


def _hits_and_score(r: dict) -> np.ndarray:
    return np.array([r["n_hits"] * 60.0 / SECONDS, r["score"]])


@pytest.fixture(scope="module")
def runs() -> dict[str, tuple[np.ndarray, dict]]:
    """Each controller's five lockstep seeds and its real-time run on seed 0. The real-time runs are
    started first, side by side in processes of their own: they wait on the 15 Hz clock while
    this process computes the lockstep runs."""
    procs = {c: realtime_eval.start(MODELS / "sim.toml", MODELS, c, "random", SECONDS, 0) for c in CONTROLLERS}
    try:
        cfg = load(MODELS / "sim.toml")
        lockstep = {
            c: np.array([_hits_and_score(run_one(cfg, c, "random", SECONDS, s, MODELS, None, True)) for s in SEEDS])
            for c in CONTROLLERS
        }
        return {c: (lockstep[c], realtime_eval.result(procs[c])) for c in CONTROLLERS}
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.slow
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_real_time_agrees_with_lockstep_within_the_seeds_spread(
    controller: str, runs: dict[str, tuple[np.ndarray, dict]]
) -> None:
    lockstep, run = runs[controller]
    assert run["clock"] == "real time" and run["ticks"] > 0.9 * 15 * SECONDS, run
    real_time = _hits_and_score(run)
    mean, spread = lockstep.mean(axis=0), lockstep.std(axis=0)
    # One real-time run against five lockstep seeds: three spreads (a five-seed spread is itself
    # uncertain; two failed once on Type 0, 64 hits/min against 40 +- 12), never tighter than 2
    # hits a minute and 0.05 in score.
    allowed = np.maximum(3 * spread, [2.0, 0.05])
    assert np.all(np.abs(real_time - mean) <= allowed), (
        f"{controller}: real time (hits/min, score) {real_time} vs lockstep {mean} +- {spread}; "
        f"{run['overruns']} overruns"
    )
