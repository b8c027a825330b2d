"""Issue 32, "Bring-up": factory-new servos (both at ID 1, 57600 bit/s) set up one at a time, on the twins.

The servo twin holds servos that share an ID as a real bus does: each acts on a packet for that
ID and their replies collide. `dtxd twin DIR --factory-new` starts the robot with its servos as
they ship; `dtxd twin DIR --unplug JOINT` / `--plug JOINT` pull one servo's cable out of the
daisy chain and put it back. The builder's flow: with both connected `servo setup` finds none
and says why; the elbow alone becomes ID 2; with the shoulder plugged back both are found.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_SUCCESS, PacketHandler, PortHandler

from dtxd.config import load
from dtxd.drivers.xm430 import XM430Driver
from dtxd.sim.dxl_bus import DxlBusTwin
from tests.support.dxl_sdk import read, write
from tests.support.twin_robot import DTXD, twin_robot

ADDR_ID, ADDR_BAUD, ADDR_TORQUE = 7, 8, 64


def _sdk(port: str, baudrate: int) -> tuple[PortHandler, PacketHandler]:
    handler = PortHandler(port)
    assert handler.openPort() and handler.setBaudRate(baudrate)
    return handler, PacketHandler(2.0)


def test_servos_that_share_an_id_collide_and_one_unplugged_leaves_the_other_alone() -> None:
    with DxlBusTwin((1, 1), baudrate=57_600) as bus:
        port, ph = _sdk(bus.port, 57_600)
        try:
            assert ph.ping(port, 1)[1] == COMM_RX_CORRUPT  # both answer at once: a garbled reply
            # Both hear a write: ID 3 for both (its status collides too).
            ph.write1ByteTxRx(port, 1, ADDR_ID, 3)
            assert [s.dxl_id for s in bus.servos] == [3, 3]
            bus.unplug_servo(0)
            assert ph.ping(port, 3)[1] == COMM_SUCCESS
            assert write(ph, port, 3, ADDR_ID, 1, 2) == 0  # only the plugged one changes
            assert [s.dxl_id for s in bus.servos] == [3, 2]
            bus.plug_servo(0)  # powers up as it was left: ID 3, torque off
            assert ph.ping(port, 3)[1] == COMM_SUCCESS and ph.ping(port, 2)[1] == COMM_SUCCESS
            assert read(ph, port, 3, ADDR_TORQUE, 1) == 0 and read(ph, port, 3, ADDR_BAUD, 1) == 1
        finally:
            port.closePort()


def test_the_twin_refuses_a_bad_factory_start_in_one_line(tmp_path: Path) -> None:
    bad = ((["--ids", "1"], "2 IDs or more"), (["--baud", "12345"], "--baud"), (["--ids", "300", "1"], "0..252"))
    for args, problem in bad:
        r = subprocess.run([*DTXD, "twin", str(tmp_path / "t"), *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        lines = [x for x in r.stderr.splitlines() if "error" in x]  # mujoco's import logs an OpenGL line at info
        assert len(lines) == 1 and lines[0].startswith("dtxd twin: error: ") and problem in lines[0], r.stderr


@pytest.mark.slow
def test_factory_new_servos_are_set_up_one_at_a_time_on_the_twin_robot(tmp_path: Path) -> None:
    with twin_robot(tmp_path, "--factory-new") as robot:
        assert robot.info["servo_ids"] == [1, 1] and robot.info["servo_baudrate"] == 57_600

        # Both in the daisy chain, both ID 1: nothing answers, and the command says why, in one line.
        r = robot.dtxd("servo", "setup", "--ids", "1,2")
        assert r.returncode == 69, r.stderr
        errors = [x for x in r.stderr.splitlines() if x.startswith("dtxd: error:")]
        assert len(errors) == 1 and "share an ID" in errors[0] and "one servo at a time" in errors[0], r.stderr

        # The elbow alone: it becomes ID 2 (at 1 Mbit/s, current mode).
        assert robot.hands("--unplug", "shoulder") == "ok"
        r = robot.dtxd("servo", "setup", "--ids", "2")
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith("servo 1 at 57600 bit/s -> ID 2 at 1000000 bit/s: "), r.stdout
        assert "ID 1 -> 2" in r.stdout

        # The shoulder back in: still ID 1 at 57600; both are found and the shoulder keeps ID 1.
        assert robot.hands("--plug", "shoulder") == "ok"
        r = robot.dtxd("servo", "setup", "--ids", "1,2")
        assert r.returncode == 0, r.stderr
        lines = r.stdout.splitlines()
        assert lines[0].startswith("servo 1 at 57600 bit/s -> ID 1 at 1000000 bit/s: "), lines
        assert "ID 1 ->" not in lines[0]
        assert lines[1].startswith("servo 2 at 1000000 bit/s: nothing to change"), lines

        # ID 1 drives the shoulder and ID 2 the elbow, through the daemon's own driver.
        driver = XM430Driver(load(robot.config).xm430)
        try:
            driver.configure()
            driver.activate()
            before = robot.joints()
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                driver.write((0.0, 0.1))
                driver.read()
                time.sleep(0.02)
            after = robot.joints()
        finally:
            driver.close()
        # The elbow turns with its torque, the shoulder against it (the reaction on link 1): a swapped
        # pair would turn the shoulder forward.
        assert after["elbow"] - before["elbow"] > 0.05, (before, after)
        assert after["shoulder"] - before["shoulder"] < 0, (before, after)
