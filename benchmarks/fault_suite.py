"""Faults injected into a running `dtxd --sim`: does the daemon hold, and is any data lost?

One daemon on the twin (Constant pattern, recording) takes each in-process fault in turn: servo
replies lost, torque turned off under it, camera stopped, microphone stalled, a slow optimiser,
a flood of bad commands, a full schedule, a deep payload, the servo port failing (a second
reader on it, the adapter unplugged and back) and an out-of-range zero. Then processes:
SIGTERM (exit 0, torque off), and SIGKILL of a process that armed the servos (the twin's Bus
Watchdog must stop them).
Issue 23's: an unwritable state directory, a status flood at 40/s and bad puts at 3000/s (each
measured beside an idle window: `floods` in the result), a full schedule cleared, and SIGHUP.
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

from dtxd.clients.client import ClientError, request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.timeline import MAX_PENDING
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.dataset import open_run
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.dxl_reader import RawReader
from dtxd.transport import session_config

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
    """n bad puts at once: each one refused, or dropped unread past the bridge's bound, and counted."""
    zcfg, ticks = d.cfg.zenoh, d.counters["ticks"]

    def refused() -> int:
        return d.bridge.rejected + d.bridge.dropped

    before = refused()
    with zenoh.open(session_config(zcfg, client=True)) as s:
        pub = s.declare_publisher(f"dtxd/{d.robot}/cmd/target", congestion_control=zenoh.CongestionControl.BLOCK)
        _until(lambda: pub.matching_status.matching, 5.0)  # a put before the route is known is lost
        for _ in range(n):
            pub.put(payload)
    counted = _until(lambda: refused() >= before + n, 20.0)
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


def _servo_port_cases(d: Daemon) -> dict[str, bool]:
    """Issue 23: the servo port failing under the daemon, and angles that cannot be the arm's."""
    bus = d.devices.twins.bus
    reader = RawReader(bus.port)
    return {
        "servo port error": _port_fault(d, reader.start, reader.close),
        "servo unplugged": _port_fault(d, bus.unplug, bus.replug),
        "out-of-range zero": _out_of_range_zero(d),
    }


def _port_fault(d: Daemon, inject: Callable[[], None], undo: Callable[[], None]) -> bool:
    """Mode error and the bus's error published on Zenoh; held 2 s (restarts fail meanwhile); then run again."""
    errors: list[dict] = []
    with zenoh.open(session_config(d.cfg.zenoh, client=True)) as s:
        sub = s.declare_subscriber(f"dtxd/{d.robot}/error", lambda m: errors.append(json.loads(m.payload.to_bytes())))
        inject()
        tripped = _until(lambda: d.mode == "error" and "servo bus" in d.reason, 10.0)
        published = _until(lambda: any(e["source"] == d.devices.bus.name for e in errors), 5.0)
        time.sleep(2.0)
        undo()
        back = _until(lambda: d.mode == "run", 20.0)
        sub.undeclare()
    return tripped and published and back and d.supervisor.alive


def _out_of_range_zero(d: Daemon) -> bool:
    """The servos' Homing Offset makes the joints read -28 rad, as `[xm430] zero_position = 20480` did.

    Held: mode error naming the physical range, zero torque commanded and at the servos; run again once cleared.
    """
    bus, ids = d.devices.twins.bus, d.cfg.xm430.ids

    def homing(offset: int) -> None:
        with bus.lock:
            for i in ids:
                bus.servo(i).set("homing_offset", offset)

    homing(-18432)
    tripped = _until(lambda: d.mode == "error" and "physical range" in d.reason, 10.0)
    stopped = tripped and _until(
        lambda: d.last.command == [0.0, 0.0] and [bus.servo(i).get("goal_current") for i in ids] == [0, 0], 2.0
    )
    homing(0)
    return tripped and stopped and _until(lambda: d.mode == "run", 15.0)


FLOOD_SECONDS = 10.0  # issue 23's window: at most 2 overruns and no bus error tick in it, under either flood
FLOODS: dict[str, dict] = {}  # what _flood_window measured, by case: the flood beside an idle window just before
BAD_PUT = '{"v": 1, "volume": "loud"}'


def _command_cases(d: Daemon) -> dict[str, bool]:
    """Issue 23: the e-stop's file unwritable, two floods beside idle baselines, a full schedule cleared."""
    return {
        "unwritable state directory": _unwritable_state(d),
        "status flood 40/s": _flood_window(d, "status flood 40/s", ["status", "40", "get"]),
        "bad puts 3000/s": _flood_window(d, "bad puts 3000/s", ["cmd/target", "3000", "put", BAD_PUT]),
        "full schedule, then clear": _full_then_clear(d),
    }


def _unwritable_state(d: Daemon) -> bool:
    """The state directory becomes a file mid-run: an engage replies persisted false, a clear is refused,
    and the arm stays stopped until the directory is back and the e-stop cleared."""
    zcfg, robot, state = d.cfg.zenoh, d.robot, d.safety.latch.path.parent
    aside = state.with_name(state.name + ".aside")
    state.rename(aside)
    state.write_text("a file where the state directory was\n")
    try:
        engaged = request(zcfg, robot, "cmd/estop", {"estop": True})
        try:
            request(zcfg, robot, "cmd/estop", {"estop": False})
            refused = False
        except ClientError as exc:
            refused = "cannot clear" in str(exc)
        held = _until(lambda: d.mode == "estop", 5.0) and d.safety.estopped and d.last.command == [0.0, 0.0]
    finally:
        state.unlink()
        aside.rename(state)
    cleared = request(zcfg, robot, "cmd/estop", {"estop": False})["persisted"] is True
    return engaged["persisted"] is False and refused and held and cleared and _until(lambda: d.mode == "run", 10.0)


def _window(d: Daemon, flooder: list[str] | None) -> dict:
    """The control's counters over one window: FLOOD_SECONDS idle, or while a flooder process floods for that long."""
    keys = ("ticks", "overruns", "error_ticks", "commands_rejected", "commands_dropped")
    proc = None
    if flooder is None:
        before = d.counters
        time.sleep(FLOOD_SECONDS)
    else:
        endpoint, seconds = d.cfg.zenoh.listen[0], str(FLOOD_SECONDS)
        key, rest = f"dtxd/{d.robot}/{flooder[0]}", flooder[1:]
        argv = [sys.executable, "-m", "benchmarks.flood", endpoint, key, seconds, *rest]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        proc.stdout.readline()  # "flooding": its session is open, the window starts now
        before = d.counters
        proc.wait(timeout=FLOOD_SECONDS + 30)
    after = d.counters
    window = {k: after[k] - before[k] for k in keys}
    if proc is not None:
        window["sent"] = int(proc.stdout.read().strip() or 0)
    return window


def _flood_window(d: Daemon, name: str, flooder: list[str]) -> bool:
    """An idle window, then the flood: held if the flood's has at most 2 overruns and no bus error tick."""
    idle, flood = _window(d, None), _window(d, flooder)
    # An idle window past the bound says the machine itself is too busy for the flood's to mean much.
    FLOODS[name] = {"idle": idle, "flood": flood, "idle_within_bound": _within(idle)}
    print(f"{name}: idle {idle}, flood {flood}", file=sys.stderr)
    drained = _until(lambda: d.bridge.waiting == 0, 10.0)  # what it left queued, before the next case
    return _within(flood) and drained and d.mode == "run"


def _within(window: dict) -> bool:
    """Issue 23's bound on a 10 s window: at most 2 overruns and no bus error tick."""
    return window["overruns"] <= 2 and window["error_ticks"] == 0


def _full_then_clear(d: Daemon) -> bool:
    """10,000 hits far ahead: a new one is refused; `cmd/clear` empties the schedule; the next one is taken."""
    zcfg, robot = d.cfg.zenoh, d.robot
    with zenoh.open(session_config(zcfg, client=True)) as s:
        pub = s.declare_publisher(f"dtxd/{robot}/cmd/target", congestion_control=zenoh.CongestionControl.BLOCK)
        _until(lambda: pub.matching_status.matching, 5.0)  # a put before the route is known is lost
        for first in range(0, MAX_PENDING, 64):  # exactly full: 156 batches of 64 and one of 16
            hits = [{"volume": 1.0, "in": 1000 + 0.01 * i} for i in range(first, min(MAX_PENDING, first + 64))]
            pub.put(json.dumps({"v": 1, "hits": hits, "sender": "filler"}))
    full = _until(lambda: d.status()["pending_targets"] >= MAX_PENDING, 20.0)
    try:
        request(zcfg, robot, "cmd/target", {"volume": 1.5, "in": 0.5})
        refused = False
    except ClientError as exc:
        refused = "the schedule is full" in str(exc)
    cleared = request(zcfg, robot, "cmd/clear", {})["cleared"] >= MAX_PENDING
    taken = request(zcfg, robot, "cmd/target", {"volume": 1.5, "in": 0.5})["scheduled"] == 1
    seen = _until(lambda: d.last is not None and 1.5 in d.last.target, 2.0)  # the Constant pattern's are 1.0
    return full and refused and cleared and taken and seen and d.mode == "run"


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
        cases.update(_command_cases(d))  # first: the floods' windows on a bus that no case has just broken
        cases.update(_servo_port_cases(d))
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


def _sighup() -> bool:
    """SIGHUP (a closed terminal, `kill -HUP`) stops as SIGTERM does: exit 0, torque off on the way out."""
    cmd = [sys.executable, "-m", "dtxd.cli", "run", "--sim", "--seconds", "600"]
    with tempfile.TemporaryDirectory() as tmp:
        cfg, log = Path(tmp) / "dtxd.toml", Path(tmp) / "stderr.log"
        cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT + 2}"]\n[daemon]\nstate_dir = "{tmp}"\n')
        with log.open("w") as err:
            proc = subprocess.Popen([*cmd, "--config", str(cfg)], stderr=err)
        started = _until(lambda: "mode run" in log.read_text(), 90.0)
        proc.send_signal(signal.SIGHUP)
        rc = proc.wait(timeout=30)
        return started and rc == 0 and "torque off on servos" in log.read_text()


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
from dtxd.drivers.xm430 import XM430Config, XM430Driver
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
    cases["SIGHUP"] = _sighup()
    cases["SIGKILL (Bus Watchdog)"] = _sigkill_watchdog()
    held = sum(cases.values())
    summary = f"faults: {len(cases)} cases tried, {held} held, {lost} control ticks of data lost"
    print(summary, file=sys.stderr)
    return {
        "cases": cases,
        "tried": len(cases),
        "held": held,
        "data_lost_ticks": lost,
        "floods": FLOODS,  # overruns and bus error ticks (error_ticks) of each flood, beside an idle window
        "summary": summary,
        "seconds": time.monotonic() - started,
        "targets": {"held": len(cases), "data_lost_ticks": 0},
    }
