"""Faults injected into a running `dtxd --sim`: does the daemon hold, and is any data lost?

One daemon on the twin (Constant pattern, recording) takes each in-process fault in turn: servo
replies lost, torque turned off under it, camera stopped, microphone stalled, a slow optimiser,
a flood of bad commands, a full schedule, a deep payload. Then processes: SIGTERM (exit 0, torque
off), and SIGKILL of a process that armed the servos (the twin's Bus Watchdog must stop them).
A case holds when the daemon reacts as README "Safety and failure behaviour" says and is back in
`run` afterwards. Data lost: ticks with a servo reading that the recorder did not write (a tick
without one, in a bus fault, has nothing to record and shows as a gap in the run's time).
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.dataset import open_run
from dtxd.transport import session_config
from sim.dxl_bus import DxlBusTwin

PORT = 27447


def _until(cond: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def _recovers(d: Daemon, mode: str, inject: Callable[[], None], undo: Callable[[], None] | None = None) -> bool:
    """Inject, see `mode`, undo, see `run` again."""
    inject()
    seen = _until(lambda: d.mode == mode, 10.0)
    if undo is not None:
        undo()
    return seen and _until(lambda: d.mode == "run", 15.0)


def _slow_optimiser(d: Daemon) -> bool:
    step, overruns = d.controller.step, d.counters["overruns"]

    def slow(*args):  # a real optimisation, made 0.3 s late
        time.sleep(0.3)
        return step(*args)

    d.controller.step = slow
    time.sleep(2.0)
    d.controller.step = step
    return d.counters["overruns"] > overruns and _until(lambda: d.mode == "run", 5.0)


def _flood(d: Daemon, payload: bytes, n: int) -> bool:
    zcfg, ticks, rejected = d.cfg.zenoh, d.counters["ticks"], d.bridge.rejected
    with zenoh.open(session_config(zcfg, client=True)) as s:
        for _ in range(n):
            s.put(f"dtxd/{d.robot}/cmd/target", payload)
    counted = _until(lambda: d.bridge.rejected >= rejected + n, 20.0)
    return counted and d.counters["ticks"] > ticks and _until(lambda: d.mode == "run", 5.0)


def _full_schedule(d: Daemon) -> bool:
    hits = [{"volume": 1.0, "in": 100 + 0.01 * i} for i in range(64)]
    with zenoh.open(session_config(d.cfg.zenoh, client=True)) as s:
        for _ in range(160):
            s.put(f"dtxd/{d.robot}/cmd/target", json.dumps({"v": 1, "hits": hits}))
    _until(lambda: d.status()["pending_targets"] >= 9984, 20.0)
    ticks = d.counters["ticks"]
    time.sleep(1.0)
    d.timeline.clear()
    return d.counters["ticks"] > ticks + 10 and d.mode == "run"


def _in_process(quick: bool) -> tuple[dict[str, bool], int]:
    folder = Path(tempfile.mkdtemp(prefix="dtxd-faults-"))
    cfg = dataclasses.replace(
        Config(),
        daemon=DaemonConfig(pattern="constant", record=str(folder / "runs"), state_dir=str(folder / "state")),
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",)),
    )
    d = Daemon(cfg, sim=True, seed=0)
    ticks: list[int] = []
    d.tick_listeners.append(lambda rec: ticks.append(rec.tick) if rec.angle is not None else None)
    cases: dict[str, bool] = {}
    with running_in_thread(d):
        dev = d.devices
        bus = dev.twins.bus
        cases["servo reply loss"] = _recovers(d, "error", lambda: setattr(bus.faults, "drop", 40))
        cases["torque off under the daemon"] = _recovers(
            d,
            "estop",
            lambda: [bus.servo(i).set("torque_enable", 0) for i in cfg.xm430.ids],
            lambda: setattr(d.safety, "estopped", False),
        )
        cases["camera stop"] = _recovers(d, "safe", dev.camera.deactivate, dev.camera.activate)
        cases["mic stall"] = _recovers(d, "safe", dev.mic.deactivate, dev.mic.activate)
        cases["optimiser overrun"] = _slow_optimiser(d)
        cases["bad command flood"] = _flood(d, b'{"v": 1, "volume": "loud"}', 500 if quick else 5000)
        cases["deep payload"] = _flood(d, b"[" * 2000 + b"]" * 2000, 10)
        cases["full schedule"] = _full_schedule(d)
        cases["e-stop"] = _recovers(
            d, "estop", lambda: setattr(d.safety, "estopped", True), lambda: setattr(d.safety, "estopped", False)
        )
    recorded = sum(open_run(p).n_steps for p in (folder / "runs").glob("*.zarr"))
    return cases, len(ticks) - recorded


def _sigterm() -> bool:
    cmd = [sys.executable, "-m", "dtxd.cli", "run", "--sim", "--seconds", "600"]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "dtxd.toml"
        cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT + 1}"]\n[daemon]\nstate_dir = "{tmp}"\n')
        proc = subprocess.Popen([*cmd, "--config", str(cfg)], stderr=subprocess.PIPE, text=True)
        time.sleep(25.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    return proc.returncode == 0 and "torque off on servos" in err


def _sigkill_watchdog() -> bool:
    """A process arms the servos and dies by SIGKILL: the Bus Watchdog turns their goal to nothing."""
    with DxlBusTwin((1, 2)) as twin:
        child = subprocess.Popen([sys.executable, "-c", _ARM.format(port=twin.port)], stdout=subprocess.PIPE, text=True)
        armed = child.stdout.readline().strip() == "armed"
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
        stopped = _until(lambda: all(twin.servo(i).get("bus_watchdog") == 0xFF for i in (1, 2)), 2.0)
        return armed and stopped


_ARM = """
import time
from drivers.xm430 import XM430Config, XM430Driver
d = XM430Driver(XM430Config(port={port!r}))
d.configure(); d.activate()
import numpy as np
d.write(np.array([0.1, 0.1])); d.read()
print("armed", flush=True)
while True:
    time.sleep(1)
"""


def run(quick: bool = False) -> dict:
    """Every case once; one summary line on stderr."""
    started = time.monotonic()
    cases, lost = _in_process(quick)
    cases["SIGTERM"] = _sigterm()
    cases["SIGKILL (Bus Watchdog)"] = _sigkill_watchdog()
    held = sum(cases.values())
    summary = f"faults: {len(cases)} cases tried, {held} held, {lost} control ticks of data lost"
    print(summary, file=sys.stderr)
    return {
        "cases": cases,
        "tried": len(cases),
        "held": held,
        "data_lost_ticks": lost,
        "summary": summary,
        "seconds": time.monotonic() - started,
        "targets": {"held": len(cases), "data_lost_ticks": 0},
    }
