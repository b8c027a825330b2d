"""Twin world speed: physics per 15 Hz control period, with and without a 640x480 frame."""

from __future__ import annotations

import time

import numpy as np

from dtxd.control.babble import RandomTorque
from dtxd.dtxnet.config import BabbleConfig
from dtxd.sim.world import World

PERIODS = 1500  # 100 s of simulated babbling
QUICK_PERIODS = 30  # a smoke run, for the tests


def _babble(world: World, periods: int, render: bool) -> tuple[float, list[float]]:
    babble = RandomTorque(BabbleConfig(), np.random.default_rng(0))
    frame_ms = []
    start = time.perf_counter()
    for _ in range(periods):
        world.step(babble(world.joint_state().angle))
        world.pull_audio()
        if render:
            t = time.perf_counter()
            world.render()
            frame_ms.append((time.perf_counter() - t) * 1e3)
    return time.perf_counter() - start, frame_ms


def run(quick: bool = False) -> dict:
    """Wall time per control period of babbling, as a multiple of real time, and frame times."""
    periods = QUICK_PERIODS if quick else PERIODS
    world = World(seed=0)
    try:
        period = 1.0 / world.params.control_rate
        world.render()  # the GL context is made once; do not time it
        physics_s, _ = _babble(world, periods, render=False)
        world.reset()
        rendered_s, frame_ms = _babble(world, periods, render=True)
    finally:
        world.close()
    return {
        "periods": periods,
        "substeps_per_period": world.params.substeps,
        "physics_ms_per_period": 1e3 * physics_s / periods,
        "physics_x_realtime": periods * period / physics_s,
        "with_frame_ms_per_period": 1e3 * rendered_s / periods,
        "with_frame_x_realtime": periods * period / rendered_s,
        "frame_640x480_ms_median": float(np.median(frame_ms)),
        "frame_640x480_ms_p99": float(np.percentile(frame_ms, 99)),
        "targets": {"physics_x_realtime_min": 100.0, "frame_640x480_ms_max": 5.0},
    }
