"""Issue 32, "Bring-up": `dtxd servo jog` on the twin robot, with the builder's eyes on it.

The twin robot is started with its elbow servo mounted upside down (`dtxd twin DIR --reversed
elbow`): its encoder counts with its current as any servo's does, but its positive turns the
joint clockwise seen from above, against the model. The builder's eyes are `dtxd twin DIR
--joints` (where the joints really are): the test answers jog's questions from what it sees,
jog names the elbow and what to set, and with Drive Mode's reverse bit set both are right.
"""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path

import pytest
from dynamixel_sdk import PacketHandler, PortHandler

from tests.support.dxl_sdk import read, write
from tests.support.twin_robot import DTXD, TwinRobot, twin_robot

ADDR_DRIVE_MODE, ADDR_TORQUE, ADDR_WATCHDOG = 10, 64, 98
JOINTS = ("shoulder", "elbow")


def _sdk(robot: TwinRobot) -> tuple[PortHandler, PacketHandler]:
    port, ph = PortHandler(robot.info["servo_port"]), PacketHandler(2.0)
    assert port.openPort() and port.setBaudRate(1_000_000)
    return port, ph


def _left(robot: TwinRobot) -> list[tuple[int, int]]:
    """Each servo's Torque Enable and Bus Watchdog, as jog left them."""
    port, ph = _sdk(robot)
    try:
        return [(read(ph, port, i, ADDR_TORQUE, 1), read(ph, port, i, ADDR_WATCHDOG, 1)) for i in (1, 2)]
    finally:
        port.closePort()


def _jog_watched(robot: TwinRobot) -> tuple[subprocess.CompletedProcess, list[float]]:
    """`dtxd servo jog`, each question answered by looking at the arm; the run and each joint's turn seen."""
    cmd = [*DTXD, "--config", str(robot.config), "servo", "jog"]
    proc = subprocess.Popen(
        cmd, env=robot.env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    killer = threading.Timer(120, proc.kill)  # a question never asked must not hang the suite
    killer.start()
    seen, err, at_rest = [], [], {}
    try:
        for line in proc.stderr:
            err.append(line)
            if "Enter to start" in line:
                proc.stdin.write("\n")
            elif line.startswith("Watch joint"):
                at_rest = robot.joints()
                proc.stdin.write("\n")
            elif line.startswith("Did joint"):
                name = JOINTS[int(line.split()[2]) - 1]
                turned = robot.joints()[name] - at_rest[name]
                seen.append(turned)
                proc.stdin.write("y\n" if turned > 0 else "n\n")  # counter-clockwise from above: positive
            else:
                continue
            proc.stdin.flush()
        out = proc.stdout.read()
        proc.wait(timeout=30)
    finally:
        killer.cancel()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, "".join(err)), seen


@pytest.mark.slow
def test_jog_finds_the_servo_mounted_the_other_way_and_its_reverse_bit_puts_it_right(tmp_path: Path) -> None:
    with twin_robot(tmp_path, "--reversed", "elbow") as robot:
        r, seen = _jog_watched(robot)
        assert r.returncode == 0, r.stderr
        assert seen[0] > 0.02 and seen[1] < -0.02, seen  # what the eyes saw: the elbow went clockwise
        lines = r.stdout.splitlines()
        assert (
            lines[0].startswith("joint 1 (shoulder), servo 1: +0.")
            and "its encoder counts with its current" in lines[0]
        )
        assert "the model's positive direction (Drive Mode normal)" in lines[1], lines
        assert lines[2].startswith("joint 2 (elbow), servo 2: +0.")  # its encoder counts up all the same
        assert "the model's negative; set Drive Mode (address 10) bit 0 (reverse) of servo 2" in lines[3], lines
        assert _left(robot) == [(0, 0), (0, 0)]  # torque off, watchdog back off

        port, ph = _sdk(robot)  # what jog says to do
        try:
            assert write(ph, port, 2, ADDR_DRIVE_MODE, 1, 1) == 0
        finally:
            port.closePort()
        r, seen = _jog_watched(robot)
        assert r.returncode == 0, r.stderr
        assert seen[0] > 0.02 and seen[1] > 0.02, seen
        lines = r.stdout.splitlines()
        assert "the model's positive direction (Drive Mode normal)" in lines[1], lines
        assert "the model's positive direction (Drive Mode reverse)" in lines[3], lines


@pytest.mark.slow
def test_jog_without_asking_reports_the_turns_and_refuses_bad_input_in_one_line(tmp_path: Path) -> None:
    with twin_robot(tmp_path) as robot:
        r = robot.dtxd("servo", "jog", "--yes")
        assert r.returncode == 0, r.stderr
        lines = r.stdout.splitlines()
        for k, name in enumerate(JOINTS):
            turns = lines[2 * k].split(": ")[1].split(", ")
            up, down = float(turns[0].split()[0]), float(turns[1].split()[0])
            assert 0.02 < up < 0.6 and -0.6 < down < -0.02, lines  # small: a fifth of the torque limit, 0.2 s
            assert lines[2 * k].startswith(f"joint {k + 1} ({name}), servo {k + 1}: ")
            assert "check by eye: under + it must turn counter-clockwise" in lines[2 * k + 1]
        assert _left(robot) == [(0, 0), (0, 0)]

        for args, code, problem in (
            (["--yes", "--torque", "0.5"], 78, "--torque must be in (0, 0.3]"),
            (["--yes", "--seconds", "3"], 78, "--seconds"),
            ([], 78, "no answer on stdin: give --yes"),  # stdin at its end: nobody to confirm
        ):
            r = robot.dtxd("servo", "jog", *args, stdin=subprocess.DEVNULL)
            assert r.returncode == code, r.stderr
            errors = [x for x in r.stderr.splitlines() if x.startswith("dtxd: error:") or "Traceback" in x]
            assert len(errors) == 1 and problem in errors[0], r.stderr
        assert _left(robot) == [(0, 0), (0, 0)]
