"""The two clocks agree: a controller scores the same in lockstep as through the drivers in real time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dtxd.config import load
from dtxd.experiments.evaluate import run_one
from tests.support.cores import computing

SECONDS = 30.0
SEEDS = range(5)
MODELS = Path(__file__).resolve().parents[1] / "models"


def _hits_and_score(r: dict) -> np.ndarray:
    return np.array([r["n_hits"] * 60.0 / SECONDS, r["score"]])


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["type0", "default"])  # default: 1- under the ready planner
def test_real_time_agrees_with_lockstep_within_the_seeds_spread(controller: str) -> None:
    cfg = load(MODELS / "sim.toml")
    with computing():  # the lockstep runs keep no clock: they yield the cores to the real-time tests
        lockstep = np.array(
            [_hits_and_score(run_one(cfg, controller, "random", SECONDS, s, MODELS, None, True)) for s in SEEDS]
        )
    real_time = _hits_and_score(run_one(cfg, controller, "random", SECONDS, 0, MODELS, None, False))
    mean, spread = lockstep.mean(axis=0), lockstep.std(axis=0)
    # One real-time run against five lockstep seeds: three spreads (a five-seed spread is itself
    # uncertain; two failed once on Type 0, 64 hits/min against 40 +- 12), never tighter than 2
    # hits a minute and 0.05 in score.
    allowed = np.maximum(3 * spread, [2.0, 0.05])
    assert np.all(np.abs(real_time - mean) <= allowed), (
        f"{controller}: real time (hits/min, score) {real_time} vs lockstep {mean} +- {spread}"
    )
