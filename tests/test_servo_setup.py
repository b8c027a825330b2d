"""Issue 25, "Bring-up": `dtxd servo setup` and `dtxd servo zero` on the servo twin, through dynamixel-sdk.

The commands run through `dtxd.cli.main` against a twin bus (`sim.dxl_bus.DxlBusTwin`) whose
servos start as from the factory (57600 bit/s, position mode, 500 us return delay), one with an
overload error latched; what they leave behind is read back with dynamixel-sdk's own calls and
by the XM430 driver.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from dtxd.bringup import store_zero
from dtxd.cli import main
from dtxd.config import load
from dtxd.drivers.xm430 import XM430Config, XM430Driver
from dtxd.drivers.xm430_setup import Found, SetupRefused, assign
from dtxd.sim.dxl_bus import DxlBusTwin
from tests.support.dxl_sdk import read, write
from tests.support.loopback import wait_for

ADDR_ID, ADDR_BAUD, ADDR_RETURN_DELAY, ADDR_DRIVE_MODE, ADDR_MODE = 7, 8, 9, 10, 11
ADDR_HOMING_OFFSET, ADDR_TORQUE, ADDR_HW_ERROR, ADDR_POSITION = 20, 64, 70, 132
OVERLOAD = 1 << 5
COMMENTED = """\
# the robot in the lab
[xm430]                  # the servo bus
port = "{port}"          # the twin's pty
zero_position = 1000     # written by dtxd servo zero
"""


def _config(tmp_path: Path, port: str) -> Path:
    path = tmp_path / "dtxd.toml"
    path.write_text(COMMENTED.format(port=port))
    return path


def _sdk(port: str, baudrate: int) -> tuple[PortHandler, PacketHandler]:
    handler = PortHandler(port)
    assert handler.openPort() and handler.setBaudRate(baudrate)
    return handler, PacketHandler(2.0)


def _answering(port: PortHandler, ph: PacketHandler, ids: range | tuple[int, ...]) -> list[int]:
    return [i for i in ids if ph.ping(port, i)[1] == COMM_SUCCESS]


def _error_line(capsys) -> str:
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("dtxd: error: ") or "Traceback" in x]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture
def factory_bus():
    """Servos 1 and 7 as they come from the factory, at 57600 bit/s; servo 7 with an overload latched."""
    with DxlBusTwin((1, 7), baudrate=57_600, hardware_errors={7: OVERLOAD}) as bus:
        yield bus


# -- the twin: what setup relies on -----------------------------------------------------------
def test_the_twin_keeps_eeprom_across_a_reboot_and_answers_at_the_new_id_and_rate(factory_bus) -> None:
    port, ph = _sdk(factory_bus.port, 57_600)
    try:
        assert read(ph, port, 1, ADDR_MODE, 1) == 3 and ph.read1ByteTxRx(port, 1, ADDR_RETURN_DELAY)[0] == 250
        for addr, value in ((ADDR_MODE, 0), (ADDR_RETURN_DELAY, 0), (ADDR_DRIVE_MODE, 1), (ADDR_HOMING_OFFSET, -300)):
            assert write(ph, port, 1, addr, 4 if addr == ADDR_HOMING_OFFSET else 1, value) == 0
        assert write(ph, port, 1, ADDR_ID, 1, 3) == 0  # answered under the ID it was sent to
        assert _answering(port, ph, (1, 3)) == [3]
        assert write(ph, port, 3, ADDR_BAUD, 1, 3) == 0  # 1 Mbit/s from the next packet on
        assert _answering(port, ph, (3,)) == []
        assert port.setBaudRate(1_000_000)
        assert ph.reboot(port, 3) == (COMM_SUCCESS, 0)
        assert wait_for(lambda: _answering(port, ph, (3,)) == [3], 3.0)
        kept = [read(ph, port, 3, a, 1) for a in (ADDR_ID, ADDR_BAUD, ADDR_MODE, ADDR_RETURN_DELAY, ADDR_DRIVE_MODE)]
        assert kept == [3, 3, 0, 0, 1]
        assert read(ph, port, 3, ADDR_HOMING_OFFSET, 4) == -300
    finally:
        port.closePort()


def test_the_twin_starts_a_servo_with_a_hardware_error_that_a_reboot_clears(factory_bus) -> None:
    port, ph = _sdk(factory_bus.port, 57_600)
    try:
        value, result, error = ph.read1ByteTxRx(port, 7, ADDR_HW_ERROR)
        assert (value, result, error) == (OVERLOAD, COMM_SUCCESS, 0x80)  # the alert bit on every status
        assert ph.write1ByteTxRx(port, 7, ADDR_TORQUE, 1) == (COMM_SUCCESS, 0x80 | 1)  # result fail: no torque
        assert ph.read1ByteTxRx(port, 1, ADDR_HW_ERROR) == (0, COMM_SUCCESS, 0)
        assert ph.reboot(port, 7)[0] == COMM_SUCCESS
        assert wait_for(lambda: ph.read1ByteTxRx(port, 7, ADDR_HW_ERROR) == (0, COMM_SUCCESS, 0), 3.0)
    finally:
        port.closePort()


def test_the_twin_refuses_a_hardware_error_for_a_servo_it_does_not_have() -> None:
    with pytest.raises(ValueError, match="hardware_errors"):
        DxlBusTwin((1, 2), hardware_errors={3: OVERLOAD})


# -- dtxd servo setup -------------------------------------------------------------------------
@pytest.mark.slow
def test_setup_gives_factory_servos_the_arms_settings_and_a_second_run_changes_nothing(
    factory_bus, tmp_path: Path, capsys
) -> None:
    cfg = _config(tmp_path, factory_bus.port)
    assert main(["servo", "setup", "--config", str(cfg)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2, lines
    first, second = lines
    assert first.startswith("servo 1 at 57600 bit/s -> ID 1 at 1000000 bit/s: "), first
    assert second.startswith("servo 7 at 57600 bit/s -> ID 2 at 1000000 bit/s: overload error (0x20) cleared by reboot")
    for line in lines:
        for change in ("operating mode position -> current", "return delay 500 us -> 0 us", "57600 -> 1000000 bit/s"):
            assert change in line, line
    assert "ID 7 -> 2" in second and "ID 1 ->" not in first

    port, ph = _sdk(factory_bus.port, 1_000_000)
    try:
        assert _answering(port, ph, (1, 2, 7)) == [1, 2]
        for dxl_id in (1, 2):
            got = [read(ph, port, dxl_id, a, 1) for a in (ADDR_BAUD, ADDR_MODE, ADDR_RETURN_DELAY, ADDR_DRIVE_MODE)]
            assert got == [3, 0, 0, 0]  # 1 Mbit/s, current, 0 us, normal
            assert ph.read1ByteTxRx(port, dxl_id, ADDR_HW_ERROR) == (0, COMM_SUCCESS, 0)  # no alert bit either
            assert read(ph, port, dxl_id, ADDR_TORQUE, 1) == 0
        assert port.setBaudRate(57_600)
        assert _answering(port, ph, (1, 2, 7)) == []
    finally:
        port.closePort()

    # The driver finds the bus as it expects it: IDs 1, 2 at 1 Mbit/s, and drives it.
    driver = XM430Driver(load(cfg).xm430)
    try:
        driver.configure()
        driver.activate()
        assert driver.read().angle.shape == (2,)
    finally:
        driver.close()

    # Again, at the rate it set (a scan of every rate is the first run's; none answers at 57600 now).
    assert main(["servo", "setup", "--config", str(cfg), "--scan-baud", "1000000"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "servo 1 at 1000000 bit/s: nothing to change (operating mode current, return delay 0 us, drive mode normal,"
        " no hardware error)",
        "servo 2 at 1000000 bit/s: nothing to change (operating mode current, return delay 0 us, drive mode normal,"
        " no hardware error)",
        f"nothing changed: the servos on {factory_bus.port} were set up already",
    ]


def test_setup_with_ids_and_baudrate_options_sets_one_servo(tmp_path: Path, capsys) -> None:
    # One servo connected at a time, as factory-new ones (all ID 1) must be.
    with DxlBusTwin((1,), baudrate=57_600) as bus:
        cfg = _config(tmp_path, "/dev/unused")
        argv = ["servo", "setup", "--config", str(cfg), "--port", bus.port, "--ids", "5", "--baudrate", "2000000"]
        assert main([*argv, "--scan-baud", "57600"]) == 0
        (line,) = capsys.readouterr().out.splitlines()
        assert line.startswith("servo 1 at 57600 bit/s -> ID 5 at 2000000 bit/s: ") and "ID 1 -> 5" in line
        port, ph = _sdk(bus.port, 2_000_000)
        try:
            assert _answering(port, ph, (1, 5)) == [5]
        finally:
            port.closePort()


def test_setup_refuses_more_servos_than_ids_and_writes_nothing(tmp_path: Path, capsys) -> None:
    with DxlBusTwin((1, 4, 9), baudrate=57_600) as bus:
        cfg = _config(tmp_path, bus.port)
        assert main(["servo", "setup", "--config", str(cfg), "--scan-baud", "57600"]) != 0
        line = _error_line(capsys)
        assert "found 3 servos" in line and bus.port in line and "for 2 IDs (1, 2)" in line, line
        assert [(s.dxl_id, s.get("baud_rate"), s.get("operating_mode")) for s in bus.servos] == [
            (1, 1, 3),
            (4, 1, 3),
            (9, 1, 3),
        ]


def test_setup_of_a_port_with_no_servo_names_the_port_and_dtxd_scan(tmp_path: Path, capsys) -> None:
    with DxlBusTwin((1, 2)) as bus:
        bus.faults.removed = {1, 2}  # powered off: nothing answers at any rate
        cfg = _config(tmp_path, bus.port)
        rates = ["--scan-baud", "57600", "--scan-baud", "1000000"]  # the slow 9600 scan says nothing more here
        assert main(["servo", "setup", "--config", str(cfg), *rates]) != 0
        line = _error_line(capsys)
        assert "no servo answered" in line and bus.port in line and "`dtxd scan`" in line, line
        assert "at 57600, 1000000 bit/s" in line, line


def test_setup_of_a_port_that_does_not_exist_names_it_and_dtxd_scan(tmp_path: Path, capsys) -> None:
    missing = str(tmp_path / "ttyUSB-gone")
    cfg = _config(tmp_path, missing)
    assert main(["servo", "setup", "--config", str(cfg)]) != 0
    line = _error_line(capsys)
    assert missing in line and "No such file or directory" in line and "`dtxd scan`" in line, line


@pytest.mark.parametrize(
    ("found", "ids", "named"),
    [
        ([(1, 57_600), (1, 1_000_000)], (1, 2), "share ID 1"),
        ([(2, 57_600), (3, 57_600)], (1, 2), "servo 2 on P already has one of the IDs 1, 2 but would become 1"),
        ([(1, 57_600)], (1, 2), "found 1 servo on P (ID 1 at 57600 bit/s) for 2 IDs (1, 2)"),
    ],
)
def test_assign_refuses_what_it_cannot_decide(found, ids, named) -> None:
    with pytest.raises(SetupRefused) as err:
        assign("P", [Found(i, b, 1030) for i, b in found], ids, (57_600, 1_000_000))
    assert named in str(err.value) and "\n" not in str(err.value)


def test_assign_keeps_a_set_up_bus_and_orders_new_servos_by_id() -> None:
    def plan(found, ids):
        return [(f.dxl_id, i) for f, i in assign("P", [Found(x, 57_600, 1030) for x in found], ids, (57_600,))]

    assert plan([1, 2], (2, 1)) == [(1, 1), (2, 2)]  # already set up: nothing moves, whatever the order of ids
    assert plan([1, 7], (1, 2)) == [(1, 1), (7, 2)]
    assert plan([3, 7], (1, 2)) == [(3, 1), (7, 2)]
    with pytest.raises(SetupRefused, match="model 1060"):
        assign("P", [Found(1, 57_600, 1060)], (1,), (57_600,))


# -- dtxd servo zero --------------------------------------------------------------------------
@pytest.fixture
def arm_bus():
    """Servos 1 and 2 as setup leaves them: 1 Mbit/s, current mode."""
    with DxlBusTwin((1, 2)) as bus:
        for s in bus.servos:
            s.set("operating_mode", 0)
        yield bus


def _angles(cfg: XM430Config) -> np.ndarray:
    driver = XM430Driver(cfg)
    try:
        driver.configure()
        driver.activate()
        return driver.read().angle
    finally:
        driver.close()


def test_zero_makes_the_held_pose_0_rad_and_keeps_the_config_files_comments(arm_bus, tmp_path: Path, capsys) -> None:
    cfg = _config(tmp_path, arm_bus.port)
    arm_bus.sense([0.3, -0.5], [0.0, 0.0], [0.0, 0.0])  # the arm held at its zero pose
    assert main(["servo", "zero", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out.splitlines()
    shoulder, elbow = 2048 + round(0.3 / (2 * math.pi) * 4096), 2048 + round(-0.5 / (2 * math.pi) * 4096)
    assert out == [
        f"servo 1: Present Position {shoulder} at the zero pose; Homing Offset 0 -> {2048 - shoulder};"
        " it reads 2048 there now",
        f"servo 2: Present Position {elbow} at the zero pose; Homing Offset 0 -> {2048 - elbow};"
        " it reads 2048 there now",
        f"zero_position = 2048 -> [xm430] of {cfg}",
    ]
    text = cfg.read_text()
    assert text == COMMENTED.format(port=arm_bus.port).replace(
        "zero_position = 1000     #", "zero_position = 2048     #"
    ), text
    loaded = load(cfg).xm430
    assert loaded.zero_position == 2048
    np.testing.assert_allclose(_angles(loaded), [0.0, 0.0], atol=2 * math.pi / 4096)
    arm_bus.sense([0.5, -0.2], [0.0, 0.0], [0.0, 0.0])
    np.testing.assert_allclose(_angles(loaded), [0.2, 0.3], atol=2 * math.pi / 4096)

    # The offsets are EEPROM: a reboot (a power cycle) keeps them.
    port, ph = _sdk(arm_bus.port, 1_000_000)
    try:
        for dxl_id in (1, 2):
            assert ph.reboot(port, dxl_id)[0] == COMM_SUCCESS
        arm_bus.sense([0.3, -0.5], [0.0, 0.0], [0.0, 0.0])
        assert wait_for(lambda: _answering(port, ph, (1, 2)) == [1, 2], 3.0)
        assert [read(ph, port, i, ADDR_POSITION, 4) for i in (1, 2)] == [2048, 2048]
    finally:
        port.closePort()


def test_zero_of_a_joint_a_turn_round_since_power_on_holds_after_the_next_one(arm_bus, tmp_path: Path, capsys) -> None:
    cfg = _config(tmp_path, arm_bus.port)
    arm_bus.sense([2 * math.pi + 0.3, 0.0], [0.0, 0.0], [0.0, 0.0])  # current mode counts the turn
    assert main(["servo", "zero", "--config", str(cfg)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    within = round(0.3 / (2 * math.pi) * 4096)
    expected = f"servo 1: Present Position {2048 + 4096 + within} at the zero pose; Homing Offset 0 -> {-within};"
    assert first.startswith(expected), first
    assert first.endswith("it reads 2048 there now")  # after the reboot that forgot the turn


def test_zero_refuses_servos_that_are_not_there_and_writes_nothing(tmp_path: Path, capsys) -> None:
    with DxlBusTwin((1, 2), baudrate=57_600) as bus:  # not set up yet: 57600, not the config's 1 Mbit/s
        cfg = _config(tmp_path, bus.port)
        assert main(["servo", "zero", "--config", str(cfg)]) != 0
        line = _error_line(capsys)
        assert "servos 1, 2 not answering" in line and bus.port in line and "`dtxd servo setup`" in line, line
        assert cfg.read_text() == COMMENTED.format(port=bus.port)


def test_zero_refuses_a_servo_with_a_hardware_error(tmp_path: Path, capsys) -> None:
    with DxlBusTwin((1, 2), hardware_errors={2: OVERLOAD}) as bus:
        cfg = _config(tmp_path, bus.port)
        assert main(["servo", "zero", "--config", str(cfg)]) != 0
        line = _error_line(capsys)
        assert "servo 2" in line and "overload error" in line and "`dtxd servo setup`" in line, line
        assert [s.get("homing_offset") for s in bus.servos] == [0, 0]


def test_zero_needs_a_config_file(capsys) -> None:
    assert main(["servo", "zero"]) != 0
    assert "give --config FILE" in _error_line(capsys)


def test_store_zero_adds_the_key_to_a_file_without_it_and_keeps_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text('# my robot\n[robot]\nid = "left"   # which one\n')
    store_zero(path, [2048, 2048])
    assert path.read_text().startswith('# my robot\n[robot]\nid = "left"   # which one\n')
    assert load(path).xm430.zero_position == 2048 and load(path).robot.id == "left"


def test_store_zero_refuses_values_the_key_cannot_hold_and_leaves_the_file(tmp_path: Path) -> None:
    path = _config(tmp_path, "/dev/ttyUSB0")
    with pytest.raises(ValueError, match="one value for all servos"):
        store_zero(path, [2048, 1900])
    with pytest.raises(ValueError, match=r"zero_position must be 0\.\.4095"):
        store_zero(path, [5000, 5000])
    assert path.read_text() == COMMENTED.format(port="/dev/ttyUSB0")
