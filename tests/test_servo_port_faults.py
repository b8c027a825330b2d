"""Issue 23 item 2: an error on the servo port itself is a driver fault, never a crash.

A second program that reads the port without its lock (`sim.dxl_reader`) makes pyserial raise
SerialException, as an unplugged USB adapter does; the twin's `unplug` closes the pty under the
driver and takes its path away, and `replug` brings it back. Everything runs on the servo twin
through dynamixel-sdk and the real driver, supervisor and daemon.
"""

from __future__ import annotations

import dataclasses
import json
import threading

import pytest
import zenoh

from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.controllers import Silent
from dtxd.control.devices import Supervisor
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.drivers.base import DriverError, State
from dtxd.drivers.xm430 import XM430Config, XM430Driver
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.dxl_reader import RawReader
from dtxd.sim.rig import BusPhysics
from dtxd.transport import session_config
from tests.support.loopback import free_port, wait_for

IDS = (1, 2)
EXPIRED = 0xFF  # Bus Watchdog after it stopped a servo


@pytest.fixture
def bus(world):
    with DxlBusTwin(IDS) as twin:
        BusPhysics(world, twin)
        yield twin


@pytest.fixture
def driver(bus):
    d = XM430Driver(XM430Config(port=bus.port, retries=2))
    d.configure()
    d.activate()
    d.write((0.1, 0.1))  # arms the Bus Watchdog
    d.read()
    yield d
    d.close()


def _register(bus: DxlBusTwin, name: str) -> list[int]:
    return [bus.servo(i).get(name) for i in IDS]


def _cycle(driver: XM430Driver, lock: threading.Lock) -> None:
    """One control cycle as the daemon's control thread runs it: skipped while the supervisor restarts.

    Only a DriverError may come out of the driver: anything else fails the test.
    """
    if not lock.acquire(blocking=False):
        return
    try:
        if driver.state is State.ACTIVE:
            driver.read()
            driver.write((0.0, 0.0))
    except DriverError:
        pass
    finally:
        lock.release()


def _supervised(driver: XM430Driver, on_error, lock: threading.Lock) -> Supervisor:
    return Supervisor((driver,), on_error, {driver: lock}, poll=0.02, backoff=0.05, max_backoff=0.2)


def test_a_raw_reader_on_the_port_is_a_driver_fault_and_the_supervisor_recovers_the_bus(bus, driver) -> None:
    lock, reports = threading.Lock(), []
    with _supervised(driver, lambda source, error: reports.append(error), lock) as sup:
        with RawReader(bus.port):
            # Replies stolen (CommError) or pyserial's "readiness to read but no data" (PortError):
            # each one a driver fault that the supervisor reports and restarts.
            seen = wait_for(lambda: _cycle(driver, lock) or any("SerialException" in e for e in reports), 60)
            assert seen, f"the reader never made pyserial fail; reports: {reports[-3:]}"
            assert "readiness to read but returned no data" in next(e for e in reports if "SerialException" in e)
        assert wait_for(lambda: _cycle(driver, lock) or driver.state is State.ACTIVE, 15)
        with lock:
            driver.read()
        assert sup.alive and sup.restarts >= 1
    assert driver.port_errors >= 1
    driver.close()  # the SDK's busy flag was cleared: the torque-off at close goes through
    assert _register(bus, "torque_enable") == [0, 0]


def test_an_unplugged_port_tries_torque_off_and_the_bus_returns_with_the_port(bus, driver) -> None:
    bus.unplug()
    with pytest.raises(DriverError, match=f"servo port {bus.port} failed") as caught:
        driver.read()
    assert type(caught.value).__name__ == "PortError"
    assert driver.state is State.ERROR and bus.port in driver.error
    assert driver.fault_stops == 1  # tried at once; it cannot reach the servos
    lock, reports = threading.Lock(), []
    with _supervised(driver, lambda source, error: reports.append(error), lock) as sup:
        assert wait_for(lambda: any("No such file or directory" in e for e in reports), 10), reports
        # The torque-off could not get through: the servos' own watchdog stops the arm.
        assert wait_for(lambda: _register(bus, "bus_watchdog") == [EXPIRED, EXPIRED], 5)
        bus.replug()
        assert wait_for(lambda: driver.state is State.ACTIVE, 10), reports[-3:]
        with lock:
            driver.write((0.0, 0.0))
            driver.read()
        assert sup.alive and sup.restarts == 1
    assert _register(bus, "torque_enable") == [1, 1] and _register(bus, "bus_watchdog") == [25, 25]
    driver.close()
    assert _register(bus, "torque_enable") == [0, 0]


def test_the_supervisor_outlives_an_error_report_that_raises(bus, driver) -> None:
    calls: list[str] = []

    def broken(source: str, error: str) -> None:  # a publisher whose transport is down
        calls.append(error)
        raise RuntimeError("the Zenoh session is closed")

    bus.unplug()
    with pytest.raises(DriverError):
        driver.read()
    with _supervised(driver, broken, threading.Lock()) as sup:
        assert wait_for(lambda: len(calls) >= 4, 10)  # the fault and failed restarts, each reported
        bus.replug()
        assert wait_for(lambda: driver.state is State.ACTIVE, 10)
        assert sup.alive


def test_an_unplugged_port_before_the_open_is_a_driver_error_naming_it(bus) -> None:
    bus.unplug()
    d = XM430Driver(XM430Config(port=bus.port, retries=0))
    with pytest.raises(DriverError, match=f"cannot open servo port {bus.port}: No such file or directory"):
        d.configure()
    d.close()


# -- the daemon ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    base = Config()
    cfg = dataclasses.replace(
        base,
        sound=dataclasses.replace(base.sound, v_thre=0.05, v_ref=0.2),
        daemon=DaemonConfig(pattern="off", state_dir=str(tmp_path_factory.mktemp("state"))),
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
    )
    with running_in_thread(Daemon(cfg, sim=True, seed=4, controller=Silent(2, cfg.control.T_control))) as d:
        yield d
    assert d.devices.bus.state is State.FINALIZED  # closed: torque off on the way out


@pytest.fixture
def published(daemon):
    """The daemon's error documents, as a Zenoh subscriber receives them."""
    got: list[dict] = []
    with zenoh.open(session_config(daemon.cfg.zenoh, client=True)) as s:
        sub = s.declare_subscriber("dtxd/sim/error", lambda m: got.append(json.loads(m.payload.to_bytes())))
        yield got
        sub.undeclare()


def _held(daemon, published: list[dict], inject, undo, meanwhile: str = "") -> None:
    """Inject the fault: mode error, the error published (and `meanwhile` in one); undo it: mode run again."""
    restarts = daemon.supervisor.restarts
    inject()
    assert wait_for(lambda: daemon.mode == "error", 30), daemon.reason
    assert "servo bus" in daemon.reason
    ours = lambda: [e["error"] for e in published if e["source"] == daemon.devices.bus.name]  # noqa: E731
    assert wait_for(lambda: any(meanwhile in e for e in ours()), 15), ours()
    undo()
    assert wait_for(lambda: daemon.mode == "run", 30), daemon.reason
    assert daemon.supervisor.alive and daemon.supervisor.restarts > restarts


def test_the_daemon_rides_out_an_unplugged_servo_port(daemon, published) -> None:
    bus = daemon.devices.twins.bus
    _held(daemon, published, bus.unplug, bus.replug, meanwhile="No such file or directory")  # a failed restart


def test_the_daemon_rides_out_a_raw_reader_on_the_servo_port(daemon, published) -> None:
    reader = RawReader(daemon.devices.twins.bus.port)
    _held(daemon, published, reader.start, reader.close)
