"""One XM430 bus cycle (sync read of 2 servos + sync write of goal current) through the pty twin."""

from __future__ import annotations

import time

import numpy as np

from dtxd.drivers.xm430 import XM430Config, XM430Driver
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.rig import BusPhysics
from dtxd.sim.world import World

CYCLES = 2000
QUICK_CYCLES = 50


def run(quick: bool = False) -> dict:
    """Median and p99 of read + write through dynamixel-sdk and the servo twin, in ms."""
    cycles = QUICK_CYCLES if quick else CYCLES
    world = World(seed=0)
    with DxlBusTwin((1, 2)) as bus:
        BusPhysics(world, bus)
        driver = XM430Driver(XM430Config(port=bus.port))
        try:
            driver.configure()
            driver.activate()
            ms = []
            for k in range(cycles):
                t = time.perf_counter()
                driver.read()
                driver.write((0.1 * np.sin(k / 10), 0.0))
                ms.append((time.perf_counter() - t) * 1e3)
        finally:
            driver.close()
    return {
        "cycles": cycles,
        "servos": 2,
        "baudrate": driver.config.baudrate,
        "return_delay_time": driver.config.return_delay_time,
        "cycle_ms_median": float(np.median(ms)),
        "cycle_ms_p99": float(np.percentile(ms, 99)),
        "retries": driver.retried,
        "targets": {"cycle_ms_median_max": 2.0},
    }
