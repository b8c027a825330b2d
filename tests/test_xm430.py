"""The XM430 driver, through the real dynamixel-sdk, against the Protocol 2.0 servo twin."""

from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from dtxd.drivers.base import CommError, DeviceNotFound, HardwareFault, State
from dtxd.drivers.xm430 import WatchdogExpired, XM430Config, XM430Driver
from dtxd.drivers.xm430_port import scan
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.params import WorldParams
from dtxd.sim.rig import BusPhysics
from dtxd.sim.world import World
from tests.support.loopback import wait_for

KT, UNIT = 3.0 / 2.3, 2.69e-3


def _flush(driver: XM430Driver) -> None:
    """A sync write has no reply; a read after it proves the servos have taken it."""
    driver.read()


@pytest.fixture
def bus():
    with DxlBusTwin((1, 2)) as twin:
        yield twin


@pytest.fixture
def physics(bus, world):
    return BusPhysics(world, bus)


@pytest.fixture
def driver(bus, physics):
    d = XM430Driver(XM430Config(port=bus.port, retries=2))
    d.configure()
    d.activate()
    yield d
    d.close()


def test_activation_sets_current_mode_watchdog_and_torque(bus, driver) -> None:
    assert driver.state is State.ACTIVE
    for dxl_id in (1, 2):
        s = bus.servo(dxl_id)
        assert s.get("operating_mode") == 0
        assert s.get("return_delay_time") == 0
        assert s.get("bus_watchdog") == 0  # armed by the first command, not before
        assert s.get("goal_current") == 0  # not the Current Limit that the mode change left
        assert s.get("torque_enable") == 1


def test_the_first_command_arms_the_watchdog_and_a_slow_start_does_not_expire_it(bus, driver) -> None:
    time.sleep(0.6)  # the silence under test, longer than the 500 ms watchdog: a daemon waiting for its camera
    driver.read()  # no WatchdogExpired
    driver.write((0.0, 0.0))
    _flush(driver)
    assert [bus.servo(i).get("bus_watchdog") for i in (1, 2)] == [25, 25]
    assert driver.state is State.ACTIVE and driver.watchdog_expiries == 0


def test_read_converts_the_motor_side_state_to_si(world, physics, driver) -> None:
    world.reset(angle=(0.5, -0.3), velocity=(1.0, -2.0))
    physics.sense()
    r = driver.read()
    np.testing.assert_allclose(r.angle, [0.5, -0.3], atol=2 * math.pi / 4096)
    np.testing.assert_allclose(r.velocity, [1.0, -2.0], atol=0.024)
    np.testing.assert_allclose(r.torque, 0.0)


def test_write_clamps_and_converts_torque_to_goal_current(bus, driver) -> None:
    assert list(driver.write((0.2, -0.1))) == [round(0.2 / KT / UNIT), round(-0.1 / KT / UNIT)]
    _flush(driver)
    assert (bus.servo(1).get("goal_current"), bus.servo(2).get("goal_current")) == (57, -29)
    driver.write((5.0, -5.0))
    _flush(driver)
    # 0.3 N m is 85.5 units: rounded down to the Current Limit, 85 (0.298 N m), never above (issue 33)
    assert bus.servo(1).get("goal_current") == int(0.3 / KT / UNIT) == 85
    assert bus.servo(2).get("goal_current") == -85
    with pytest.raises(ValueError, match="finite"):
        driver.write((float("nan"), 0.0))


def test_a_written_torque_moves_the_world_and_is_read_back(world, physics, driver) -> None:
    driver.write((0.2, 0.0))
    _flush(driver)
    physics.advance(20)
    r = driver.read()
    assert r.velocity[0] > 0.5 and r.angle[0] > 0.01
    assert r.torque[0] == pytest.approx(0.2, abs=KT * UNIT)
    np.testing.assert_allclose(r.angle[0], world.joint_state().angle[0], atol=2 * math.pi / 4096)


def test_samples_carry_host_and_servo_time(driver) -> None:
    got = []
    driver.add_listener(got.append)
    driver.read()
    time.sleep(0.05)  # the time between the reads that the servos' tick must measure
    driver.read()
    assert [s.seq for s in got] == [0, 1]
    assert got[1].host_time > got[0].host_time
    assert 0.03 < got[1].device_time - got[0].device_time < 0.5  # the Realtime Tick, in s


@pytest.mark.parametrize("fault", ["drop", "corrupt", "truncate"])
def test_a_lost_or_broken_reply_is_retried(bus, driver, fault: str) -> None:
    setattr(bus.faults, fault, 1)
    driver.read()
    assert driver.retried == 1
    assert driver.state is State.ACTIVE


def test_a_delayed_reply_within_the_timeout_is_accepted(bus, driver) -> None:
    bus.faults.delay, bus.faults.delayed = 0.01, 1
    driver.read()
    assert driver.retried == 0


def test_persistent_loss_is_a_comm_error_naming_the_port(bus, driver) -> None:
    bus.faults.drop = 100
    with pytest.raises(CommError, match=f"after 3 attempts.*{bus.port}"):
        driver.read()
    assert driver.state is State.ERROR and driver.comm_errors == 1
    assert bus.port in driver.error


def test_hardware_error_is_reported_with_its_meaning_and_cleared_by_reboot(bus, driver) -> None:
    bus.servo(2).raise_hardware_error(1 << 5)
    with pytest.raises(HardwareFault, match=r"servo 2 .*overload error"):
        driver.read()
    assert bus.servo(2).get("torque_enable") == 0
    assert driver.state is State.ERROR
    driver.reboot(2)
    assert bus.servo(2).get("hardware_error_status") == 0
    assert driver.state is State.INACTIVE
    driver.activate()
    driver.read()
    assert bus.servo(2).get("torque_enable") == 1


def test_a_missing_servo_is_named(bus, physics) -> None:
    bus.faults.removed.add(2)
    d = XM430Driver(XM430Config(port=bus.port))
    with pytest.raises(DeviceNotFound, match=r"missing IDs \[2\]"):
        d.configure()
    assert d.state is State.ERROR
    d.close()


def test_a_servo_of_another_model_is_named(bus, physics) -> None:
    bus.servo(1).set("model_number", 1020)
    d = XM430Driver(XM430Config(port=bus.port))
    with pytest.raises(DeviceNotFound, match=r"1 \(model 1020\)"):
        d.configure()
    d.close()


def test_a_wrong_port_path_is_a_clear_error() -> None:
    d = XM430Driver(XM430Config(port="/dev/ttyUSB-nope"))
    with pytest.raises(DeviceNotFound, match="/dev/ttyUSB-nope"):
        d.configure()
    d.close()
    assert d.state is State.FINALIZED


def test_the_watchdog_stops_a_servo_whose_master_fell_silent(bus, physics) -> None:
    driver = XM430Driver(XM430Config(port=bus.port, watchdog=5))  # 100 ms
    driver.configure()
    driver.activate()
    try:
        driver.write((0.2, 0.2))
        _flush(driver)
        assert np.all(bus.torques(np.zeros(2), 0.001) > 0.1)
        # 100 ms of silence expire it; a loaded machine (a CI run) is late, so the waits are generous.
        assert wait_for(lambda: bus.servo(1).get("bus_watchdog") == 0xFF, 2.0)
        # The twin's servos drop their torque on their own next update after the expiry.
        assert wait_for(lambda: np.all(bus.torques(np.zeros(2), 0.001) == 0.0), 2.0)
        np.testing.assert_allclose(bus.torques(np.zeros(2), 0.001), 0.0)
        with pytest.raises(WatchdogExpired, match=r"servos \[1, 2\] .*100 ms"):
            driver.read()  # the expiry is seen in the cycle's own read
        assert driver.state is State.ERROR and driver.watchdog_expiries == 1
        driver.rearm()
        assert bus.servo(1).get("bus_watchdog") == 5
        driver.write((0.2, 0.2))
        _flush(driver)
        assert np.all(bus.torques(np.zeros(2), 0.001) > 0.1)
    finally:
        driver.close()


def test_close_turns_torque_off_even_after_an_error(bus, driver) -> None:
    driver.write((0.2, -0.2))
    bus.faults.removed.add(2)
    with pytest.raises(CommError):
        driver.read()
    bus.faults.removed.clear()
    driver.close()
    for dxl_id in (1, 2):
        assert bus.servo(dxl_id).get("torque_enable") == 0
        assert bus.servo(dxl_id).get("goal_current") == 0


def test_the_cycle_needs_an_active_driver(bus, driver) -> None:
    driver.deactivate()
    assert bus.servo(1).get("torque_enable") == 0
    with pytest.raises(Exception, match="active"):
        driver.read()


def test_scan_finds_the_twin_servos(bus) -> None:
    (found,) = scan([bus.port], (1_000_000,))
    assert found.servos == {1: 1030, 2: 1030}


def test_sdk_position_mode_script_reaches_its_goal() -> None:
    """What a user's ROBOTIS-example script does: Goal Position, then wait for Present Position."""
    world = World(WorldParams(torque_limit=3.0))
    with DxlBusTwin((1, 2), baudrate=57_600) as twin:  # the examples' rate, the factory default
        physics = BusPhysics(world, twin)
        port, ph = PortHandler(twin.port), PacketHandler(2.0)
        assert port.openPort() and port.setBaudRate(57600)
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
        goal = 2048 + 400
        assert ph.write4ByteTxRx(port, 1, 116, goal) == (COMM_SUCCESS, 0)
        for _ in range(60):
            physics.advance(40)
            present, result, _ = ph.read4ByteTxRx(port, 1, 132)
            if abs(present - goal) < 20:
                break
        port.closePort()
    assert result == COMM_SUCCESS and abs(present - goal) < 20


def test_the_twin_runs_on_its_own_and_prints_its_pty() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "dtxd.sim.dxl_twin", "--ids", "3", "4"], stdout=subprocess.PIPE, text=True
    )
    try:
        path = proc.stdout.readline().strip()
        port, ph = PortHandler(path), PacketHandler(2.0)
        assert port.openPort()
        assert ph.ping(port, 4)[:2] == (1030, COMM_SUCCESS)
        port.closePort()
    finally:
        proc.terminate()
        proc.wait(timeout=5)
