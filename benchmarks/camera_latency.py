"""Camera latency: a rendered frame pushed into the D435 twin until the driver's listener has it."""

from __future__ import annotations

import threading
import time

import numpy as np

from dtxd.control.babble import RandomTorque
from dtxd.drivers.base import Sample
from dtxd.drivers.d435 import D435Driver
from dtxd.dtxnet.config import BabbleConfig
from dtxd.sim.rs_twin import RealSenseTwin
from dtxd.sim.world import World

FRAMES = 300  # 20 s of 15 Hz frames
QUICK_FRAMES = 20  # a smoke run, for the tests
TIMEOUT = 2.0  # s, longest wait for one frame before the run is called broken


def _stats(ms: list[float]) -> tuple[float, float]:
    """Median and 99th percentile."""
    return float(np.median(ms)), float(np.percentile(ms, 99))


def run(quick: bool = False) -> dict:
    """Push-to-listener latency through librealsense and the driver, and the render time per frame."""
    frames = QUICK_FRAMES if quick else FRAMES
    world = World(seed=0)
    twin = RealSenseTwin(world.params.camera)
    driver = D435Driver(device=twin.device)
    arrived = threading.Event()
    received_at: list[float] = []
    stamped_at: list[float] = []

    def listener(sample: Sample) -> None:
        received_at.append(time.monotonic())
        stamped_at.append(sample.host_time)
        arrived.set()

    driver.add_listener(listener)
    babble = RandomTorque(BabbleConfig(), np.random.default_rng(0))
    render_ms, push_ms, pushed_at = [], [], []
    try:
        driver.configure()
        driver.activate()
        world.render()  # the GL context is made once; do not time it
        for _ in range(frames):
            world.step(babble(world.joint_state().angle))
            t = time.monotonic()
            image = world.render()
            t0 = time.monotonic()
            arrived.clear()
            twin.push(image, world.time)
            t1 = time.monotonic()
            if not arrived.wait(TIMEOUT):
                raise RuntimeError(f"frame {twin.pushed - 1} did not reach the listener in {TIMEOUT} s")
            render_ms.append((t0 - t) * 1e3)
            push_ms.append((t1 - t0) * 1e3)
            pushed_at.append(t0)
        stats = driver.stats
    finally:
        driver.close()
        world.close()
    latency = [(r - p) * 1e3 for r, p in zip(received_at, pushed_at, strict=True)]
    receipt = [(s - p) * 1e3 for s, p in zip(stamped_at, pushed_at, strict=True)]
    lat_med, lat_p99 = _stats(latency)
    rec_med, rec_p99 = _stats(receipt)
    push_med, push_p99 = _stats(push_ms)
    ren_med, ren_p99 = _stats(render_ms)
    return {
        "frames": frames,
        "size": f"{world.params.camera.width}x{world.params.camera.height} rgb8",
        "latency_ms_median": lat_med,  # push starts -> listener called
        "latency_ms_p99": lat_p99,
        "latency_ms_max": float(np.max(latency)),
        "receipt_ms_median": rec_med,  # push starts -> the driver stamps host time in its callback
        "receipt_ms_p99": rec_p99,
        "push_call_ms_median": push_med,  # the twin's push() call, the driver's copy included
        "push_call_ms_p99": push_p99,
        "render_ms_median": ren_med,
        "render_ms_p99": ren_p99,
        "received": stats.received,
        "dropped": stats.dropped,
    }
