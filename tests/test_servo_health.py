"""The servos' health (temperature, input voltage, hardware errors) through the real driver and the servo twin.

The faults are the twin's surroundings (`ServoTwin.set_environment`): a hot servo or a sagging
supply reads over the protocol as a real one would, and the twin latches its own errors.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from dtxd.drivers.base import DriverError, HardwareFault, State
from dtxd.drivers.xm430 import XM430Config, XM430Driver
from dtxd.drivers.xm430_health import Health, Limits
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.dxl_motor import HEAT_AT_STALL, HEAT_TAU, TORQUE_CONSTANT, MotorModel
from dtxd.sim.rig import BusPhysics
from tests.support.loopback import wait_for


@pytest.fixture
def bus():
    with DxlBusTwin((1, 2)) as twin:
        yield twin


@pytest.fixture
def driver(bus, world):
    BusPhysics(world, bus)
    d = XM430Driver(XM430Config(port=bus.port, retries=2))
    d.configure()
    d.activate()
    yield d
    d.close()


def _warnings(caplog, text: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.levelno == logging.WARNING and text in r.getMessage()]


def test_configure_reads_the_limits_temperature_and_voltage(bus, driver) -> None:
    doc = driver.health.as_dict(full=True)
    assert doc["ids"] == [1, 2] and doc["temperature"] == [30, 30] and doc["voltage"] == [12.0, 12.0]
    assert doc["hardware_error"] == [0, 0] and doc["warning"] is False and doc["warnings"] == []
    assert doc["limits"] == [{"temperature": 80, "max_voltage": 16.0, "min_voltage": 9.5}] * 2
    assert 0 <= doc["age"] < 5 and doc["polls"] == 1


def test_a_lowered_temperature_limit_is_the_one_judged(bus, world) -> None:
    bus.servo(1).set("temperature_limit", 60)  # a builder's own limit, in the servo's EEPROM
    bus.servo(1).set_environment(temperature=65)
    d = XM430Driver(XM430Config(port=bus.port))
    try:
        with pytest.raises(HardwareFault, match=r"servo 1 .*overheating error"):
            d.configure()  # the servo stopped itself at its own limit: the health says why
        assert d.health.limits[1] == Limits(temperature=60)
        assert d.health.warnings == [
            "servo 1: temperature 65 C, above its Temperature Limit 60 C (it shuts itself down: let it cool)",
            "servo 1: hardware error 0x04 (overheating error)",
        ]
    finally:
        d.close()


def test_writes_poll_the_health_once_a_period_without_waiting_for_it(bus, driver) -> None:
    driver.poll_period = 0.2
    polls = driver.health.polls
    end = time.monotonic() + 1.0
    ticks = 0
    while time.monotonic() < end:  # a 50 Hz cycle of read and write
        driver.read()
        driver.write((0.0, 0.0))
        ticks += 1
        time.sleep(0.02)
    assert wait_for(lambda: not driver._poll_queued, 2.0)
    done = driver.health.polls - polls
    assert ticks > 20 and 3 <= done <= 7, (ticks, done)  # about one poll per 0.2 s, not one a tick


def test_an_overheating_servo_warns_once_and_stops_itself_as_the_xm430_does(bus, driver, caplog) -> None:
    caplog.set_level(logging.INFO, logger="dtxd.drivers.xm430_health")
    bus.servo(2).set_environment(temperature=85)  # 85 C: past the 80 C Temperature Limit
    for _ in range(3):
        driver.poll_health()
    doc = driver.health.as_dict()
    assert doc["temperature"] == [30, 85] and doc["warning"] is True
    assert "servo 2: temperature 85 C, above its Temperature Limit 80 C" in doc["warnings"][0]
    assert len(_warnings(caplog, "temperature 85 C")) == 1  # once per crossing, not once per poll
    # The twin latched the overheating error (Shutdown's default bit 2) and dropped torque: the
    # cycle's read finds it, and the hardware error is in the health too.
    assert bus.servo(2).get("hardware_error_status") == 0x04 and bus.servo(2).get("torque_enable") == 0
    with pytest.raises(DriverError, match="servo 2"):
        driver.read()
    assert driver.state is State.ERROR
    assert driver.health.as_dict()["hardware_error"] == [0, 0x04]
    assert any("hardware error 0x04 (overheating error)" in w for w in driver.health.warnings)
    # Cooled down, rebooted: the warnings end, each with one info line.
    bus.servo(2).set_environment(temperature=70)
    driver.poll_health()
    driver.reboot(2)
    driver.activate()
    driver.read()
    assert driver.health.as_dict()["warning"] is False and driver.health.warnings == []
    cleared = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert any("back under its Temperature Limit 80 C" in m for m in cleared)
    assert any("no hardware error latched" in m for m in cleared)


def test_a_sagging_supply_warns_and_the_servos_keep_running(bus, driver, caplog) -> None:
    bus.servo(1).set_environment(voltage=9.0)
    bus.servo(2).set_environment(voltage=9.0)
    driver.poll_health()
    assert driver.health.as_dict()["voltage"] == [9.0, 9.0]
    assert [w.split(":")[0] for w in driver.health.warnings] == ["servo 1", "servo 2"]
    assert "below its Min Voltage Limit 9.5 V" in driver.health.warnings[0]
    driver.write((0.1, 0.1))
    driver.read()  # the input voltage error is not in Shutdown's default: torque stays on
    assert driver.state is State.ACTIVE
    for dxl_id in (1, 2):
        bus.servo(dxl_id).set_environment(voltage=9.6)  # within the 0.2 V hysteresis: still warned
    driver.poll_health()
    assert len(driver.health.warnings) == 2 and "9.6 V" in driver.health.warnings[0]
    for dxl_id in (1, 2):
        bus.servo(dxl_id).set_environment(voltage=12.0)
    driver.poll_health()
    assert driver.health.warnings == []
    assert len(_warnings(caplog, "below its Min Voltage Limit")) == 2


def test_a_failed_poll_is_counted_and_never_fails_the_driver(bus, driver) -> None:
    driver.write((0.0, 0.0))  # the first write arms the watchdog (writes with replies)
    assert wait_for(lambda: not driver._poll_queued, 2.0)
    driver.poll_period = 0.0
    bus.faults.drop = 100
    driver.write((0.0, 0.0))  # the write goes out (no reply to lose); the poll after it gets none
    assert wait_for(lambda: driver.health.poll_failures == 1, 5.0)
    assert driver.state is State.ACTIVE
    bus.faults.drop = 0
    driver.read()


def test_the_winding_warms_slowly_with_current() -> None:
    motor = MotorModel()
    stall_current = motor.stall_torque / TORQUE_CONSTANT
    motor.current = 0.1 * stall_current  # the arm's 0.3 N m
    for _ in range(int(2 * HEAT_TAU / 0.01)):
        motor._warm(0.01)
    assert 0.3 < motor.heat < 1.0  # under 1 C above the air
    motor.current = stall_current
    for _ in range(int(60 / 0.01)):
        motor._warm(0.01)
    assert 5 < motor.heat < 15  # a minute at stall: warming, still far from 80 C
    assert HEAT_AT_STALL * (1 - np.exp(-60 / HEAT_TAU)) == pytest.approx(motor.heat, abs=1.0)


def test_the_health_document_changes_only_with_the_readings() -> None:
    h = Health((1, 2), "xm430 test")
    doc = h._doc
    h.hardware({1: 0, 2: 0})
    assert h._doc is doc  # the per-tick path builds nothing when nothing changed
    h.update({1: (12.0, 31), 2: (12.1, 30)}, now=10.0)
    assert h.as_dict(now=10.5)["age"] == 0.5 and h.as_dict()["temperature"] == [31, 30]
