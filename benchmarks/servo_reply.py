"""Servo twin reply latency under load: GroupSyncRead of 2 servos with every core busy beside it.

Each setup is how the twin serves: its pty server in the owner's process (a thread, sharing the
GIL) or in a process of its own, at normal priority or raised (nice -10, SCHED_FIFO 10; refused
without CAP_SYS_NICE). Each load puts a CPU burner process on every core, and, in the second
and third, a thread keeping the twin owner's interpreter busy: the daemon's Python load. The
SDK client runs in the owner's process (as dtxd's driver does) or in a process of its own (as
a user's script does), which separates the twin's part from the client's own GIL waits.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, PacketHandler, PortHandler

from benchmarks.machine import cpu_burners
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.rig import BusPhysics, run_paced
from dtxd.sim.world import World

READS, QUICK_READS = 4000, 300
ADDR, LENGTH = 64, 72  # what dtxd's cycle reads: Torque Enable .. Present Position
SETUPS = (("thread", "none"), ("thread", "fifo"), ("process", "none"), ("process", "nice"), ("process", "fifo"))
LOADS = {  # name: (a GIL-bound thread in the twin's owner, the client in its own process)
    "cpu burners": (False, False),
    "cpu burners + GIL thread, client in-process": (True, False),
    "cpu burners + GIL thread, client in its own process": (True, True),
}
ROOT = Path(__file__).resolve().parents[1]


def _gil_load(stop: threading.Event) -> None:
    """The daemon's Python load: a thread that keeps the interpreter busy (and the GIL held)."""
    x = 0
    while not stop.is_set():
        for i in range(1000):
            x += i * i


def client(port_name: str, reads: int) -> tuple[list[float], int]:
    """Sync reads as dtxd's cycle does them: reply times (ms) and how many failed."""
    port, ph = PortHandler(port_name), PacketHandler(2.0)
    port.openPort()
    group = GroupSyncRead(port, ph, ADDR, LENGTH)
    for dxl_id in (1, 2):
        group.addParam(dxl_id)
    ms, failed = [], 0
    try:
        for _ in range(reads):
            t = time.perf_counter()
            failed += group.txRxPacket() != COMM_SUCCESS
            ms.append((time.perf_counter() - t) * 1e3)
            time.sleep(0.002)  # the cycle's other work
    finally:
        port.closePort()
    return ms, failed


def _measure(serve: str, priority: str, reads: int, gil: bool, own_process: bool) -> dict:
    world = World(seed=0)
    stop = threading.Event()
    with DxlBusTwin((1, 2), serve=serve, priority=priority) as bus:
        physics = BusPhysics(world, bus)
        period = BusPhysics.CHUNK * world.params.timestep
        threads = [threading.Thread(target=run_paced, args=(lambda: physics.advance(4), period, stop, 0.1))]
        threads += [threading.Thread(target=_gil_load, args=(stop,))] if gil else []
        for t in threads:
            t.start()
        try:
            if own_process:
                code = f"import json, benchmarks.servo_reply as b; print(json.dumps(b.client({bus.port!r}, {reads})))"
                out = subprocess.run(
                    [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT, timeout=600
                )
                ms, failed = json.loads(out.stdout)
            else:
                ms, failed = client(bus.port, reads)
        finally:
            stop.set()
            for t in threads:
                t.join()
        got = bus.priority
    world.close()
    return {
        "priority_got": got,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "failed": failed,
    }


def run(quick: bool = False) -> dict:
    """p50/p99/max reply time (ms) and failures of sync reads, per server setup and load."""
    reads = QUICK_READS if quick else READS
    results: dict = {}
    with cpu_burners() as burners:
        for load, (gil, own_process) in LOADS.items():
            for serve, priority in SETUPS:
                results[f"{serve}/{priority}, {load}"] = _measure(serve, priority, reads, gil, own_process)
    return {
        "reads_per_setup": reads,
        "servos": 2,
        "bytes_per_servo": LENGTH,
        "burners": burners,
        "default": "process/auto: SCHED_FIFO 10, else nice -10, else normal priority",
        "setups": results,
        "targets": {"process/fifo, cpu burners": {"p99_ms_max": 10.0, "failed": 0}},
    }
