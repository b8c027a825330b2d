"""Issue 10 on the servo bus: one owner per port, torque off only where armed, torque loss seen.

Everything runs against the Protocol 2.0 servo twin on a real pty, through dynamixel-sdk and the
XM430 driver; the second opener of the port is a real second process where it matters. Only
names that existed before these fixes are imported at module level, so each test fails on its
own behaviour on older code.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from dtxd.drivers.base import DeviceNotFound, DriverError, HardwareFault, State
from dtxd.drivers.xm430 import XM430Config, XM430Driver
from dtxd.drivers.xm430_port import scan
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.rig import BusPhysics

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
ADDR_TORQUE_ENABLE = 64

# A first process that owns the bus: it arms the servos, says so, and keeps cycling (its read
# would fail if anything turned torque off under it) until a line arrives on stdin.
HOLDER = textwrap.dedent(
    """
    import select, sys
    from dtxd.drivers.xm430 import XM430Config, XM430Driver
    d = XM430Driver(XM430Config(port=sys.argv[1], retries=2))
    d.configure()
    d.activate()
    print("armed", flush=True)
    cycles = 0
    try:
        while not select.select([sys.stdin], [], [], 0.01)[0]:
            d.read()
            d.write((0.0, 0.0))
            cycles += 1
        print(f"ok {cycles} cycles, state {d.state.value}", flush=True)
    except Exception as exc:
        print(f"failed after {cycles} cycles: {type(exc).__name__}: {exc}", flush=True)
    finally:
        d.close()
    """
)


@pytest.fixture
def bus(world):
    with DxlBusTwin((1, 2)) as twin:
        BusPhysics(world, twin)
        yield twin


@pytest.fixture
def driver(bus):
    d = XM430Driver(XM430Config(port=bus.port, retries=2))
    d.configure()
    d.activate()
    yield d
    d.close()


def _line(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, "the holder process said nothing"
    return proc.stdout.readline().strip()


def _torque_enable_via_sdk(port_path: str) -> list[int]:
    """Torque Enable of servos 1 and 2, read by a plain dynamixel-sdk client."""
    port, ph = PortHandler(port_path), PacketHandler(2.0)
    assert port.openPort()
    try:
        values = []
        for dxl_id in (1, 2):
            value, result, error = ph.read1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE)
            assert (result, error) == (COMM_SUCCESS, 0)
            values.append(value)
        return values
    finally:
        port.closePort()


def _arm_via_sdk(port_path: str) -> None:
    """Another master (a user's script) turns torque on, holding the port without a lock."""
    port, ph = PortHandler(port_path), PacketHandler(2.0)
    assert port.openPort()
    try:
        for dxl_id in (1, 2):
            assert ph.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 1) == (COMM_SUCCESS, 0)
    finally:
        port.closePort()


# -- item 6a: the port is opened exclusively -------------------------------------------------
def test_a_second_process_cannot_open_the_servo_port_of_a_running_driver(bus) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, bus.port],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env=ENV,
    )
    try:
        assert _line(holder) == "armed"
        second = XM430Driver(XM430Config(port=bus.port, retries=0))
        with pytest.raises(DeviceNotFound, match=f"{bus.port} is in use"):
            second.configure()
        assert second.state is State.ERROR and "in use" in second.error
        second.close()
        for dxl_id in (1, 2):  # the failed second opener left the arm alone
            assert bus.servo(dxl_id).get("torque_enable") == 1
        holder.stdin.write("stop\n")
        holder.stdin.flush()
        assert _line(holder).startswith("ok "), "the first process was disturbed"
        assert holder.wait(timeout=10) == 0
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(timeout=10)
    # The lock goes with the process: the port can be opened again.
    again = XM430Driver(XM430Config(port=bus.port))
    again.configure()
    again.close()


def test_a_killed_owner_releases_the_port(bus) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, bus.port],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env=ENV,
    )
    try:
        assert _line(holder) == "armed"
        with pytest.raises(DriverError, match="in use"):
            scan([bus.port], (1_000_000,))
    finally:
        holder.kill()
        holder.wait(timeout=10)
    (found,) = scan([bus.port], (1_000_000,))
    assert found.servos == {1: 1030, 2: 1030}


# -- item 6b: torque off only on servos this driver armed -------------------------------------
def test_a_driver_that_fails_configure_leaves_the_servos_armed(bus) -> None:
    _arm_via_sdk(bus.port)
    d = XM430Driver(XM430Config(port=bus.port, ids=(1, 2, 3), retries=0))
    with pytest.raises(DeviceNotFound, match=r"missing IDs \[3\]"):
        d.configure()
    d.close()
    assert _torque_enable_via_sdk(bus.port) == [1, 1]


def test_a_driver_closed_without_activate_writes_no_torque_enable(bus) -> None:
    _arm_via_sdk(bus.port)
    d = XM430Driver(XM430Config(port=bus.port))
    d.configure()
    assert d.state is State.INACTIVE
    d.close()
    assert _torque_enable_via_sdk(bus.port) == [1, 1]


def test_a_driver_that_armed_turns_torque_off_on_close(bus, driver) -> None:
    driver.read()
    driver.close()
    assert _torque_enable_via_sdk(bus.port) == [0, 0]


# -- item 6c: torque disabled under the running driver ----------------------------------------
def test_torque_disabled_under_an_active_driver_is_an_error_naming_the_servo(bus, driver) -> None:
    driver.read()
    with bus.lock:  # what another master's WRITE of Torque Enable 0 leaves in the table
        bus.servo(2).set("torque_enable", 0)
    with pytest.raises(HardwareFault, match=r"servo 2 on .*Torque Enable") as caught:
        driver.read()
    assert type(caught.value).__name__ == "TorqueDisabled"
    assert driver.state is State.ERROR and "servo 2" in driver.error
    # Configured and activated again (what the daemon does), the bus works again.
    driver.configure()
    driver.activate()
    driver.read()
    assert bus.servo(2).get("torque_enable") == 1


def test_torque_disabled_on_both_servos_names_both(bus, driver) -> None:
    driver.read()
    with bus.lock:
        bus.servo(1).set("torque_enable", 0)
        bus.servo(2).set("torque_enable", 0)
    with pytest.raises(HardwareFault, match=r"servos 1, 2 on "):
        driver.read()
    assert driver.state is State.ERROR


# -- item 12: scan and the twin's CLI ---------------------------------------------------------
def test_scan_of_a_port_that_cannot_be_opened_names_it_and_the_os_reason() -> None:
    with pytest.raises(DeviceNotFound, match="/dev/ttyUSB-nonexistent: No such file or directory"):
        scan(["/dev/ttyUSB-nonexistent"], (1_000_000,))


def test_dtxd_scan_of_a_missing_port_exits_69_with_one_error_line() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "dtxd.cli", "scan", "--port", "/dev/nonexistent"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=ENV,
    )
    assert proc.returncode == 69, proc.stderr  # EX_UNAVAILABLE
    errors = [line for line in proc.stderr.splitlines() if "error" in line.lower()]
    assert errors == [
        "dtxd: error: cannot open servo port /dev/nonexistent: No such file or directory"
        " (`dtxd scan` lists the serial ports and the servos on them)"
    ]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        (["--ids", "1"], "2 motors"),
        (["--ids", "1", "1"], "distinct"),
        (["--ids", "300", "2"], "0..252"),
        (["--ids", "x"], "invalid int"),
        (["--bogus"], "unrecognized"),
    ],
)
def test_the_twin_cli_refuses_bad_arguments_in_one_line(args: list[str], problem: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "dtxd.sim.dxl_twin", *args],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
        env=ENV,
    )
    assert proc.returncode == 2, proc.stderr  # argparse's usage error
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m dtxd.sim.dxl_twin: error:"), proc.stderr
    assert problem in lines[0]
    assert proc.stdout == ""  # no pty was opened and announced
