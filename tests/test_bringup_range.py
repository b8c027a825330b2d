"""Issue 32, "Bring-up": `dtxd servo range` on the twin robot, its joints moved by the builder's hands.

`dtxd twin DIR --sweep` is the builder moving each joint by hand, torque off, to both of its
hard stops (the twin's +-1.8 and +-2.3 rad) and back. `dtxd servo range` samples Present
Position meanwhile and writes `[babble] theta_min/theta_max` with its margin inside what it saw,
keeping the rest of the config file; a joint not moved is refused by name, and nothing is written.
"""

from __future__ import annotations

import subprocess
import time
import tomllib
from pathlib import Path

import pytest
from dynamixel_sdk import PacketHandler, PortHandler

from dtxd.config import load
from tests.support.dxl_sdk import read
from tests.support.twin_robot import DTXD, twin_robot

STOPS = ((-1.8, 1.8), (-2.3, 2.3))  # rad: the twin's hard stops (sim.params.WorldParams)
CONFIG = """\
# the robot in the lab
[xm430]
port = "{port}"   # the twin's servo pty

[babble]
du_max = 0.05     # gentler babbling
theta_min = [-1.2, -1.5]
theta_max = [0.6, 1.5]
"""


def _error_lines(r: subprocess.CompletedProcess) -> list[str]:
    return [x for x in r.stderr.splitlines() if x.startswith("dtxd: error:") or "Traceback" in x]


def _torque(port_name: str) -> list[int]:
    port, ph = PortHandler(port_name), PacketHandler(2.0)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        return [read(ph, port, i, 64, 1) for i in (1, 2)]
    finally:
        port.closePort()


@pytest.mark.slow
def test_range_by_hand_becomes_the_soft_limits_with_the_margin_and_the_file_keeps_the_rest(tmp_path: Path) -> None:
    with twin_robot(tmp_path) as robot:
        robot.config.write_text(CONFIG.format(port=robot.info["servo_port"]))
        cmd = [*DTXD, "--config", str(robot.config), "servo", "range", "--seconds", "14", "--margin", "0.1"]
        started = time.monotonic()
        ranging = subprocess.Popen(cmd, env=robot.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(2.0)  # it has the bus and samples: the builder starts moving the arm
        answer = robot.hands("--sweep")
        assert answer.startswith("ok"), answer
        sweep = float(answer.split()[1])
        out, err = ranging.communicate(timeout=60)
        took = time.monotonic() - started
        assert ranging.returncode == 0, err
        assert sweep + 2.0 < 14.0 < took < 30.0, (sweep, took)

        text = robot.config.read_text()
        doc = tomllib.loads(text)
        for k, (lo, hi) in enumerate(STOPS):
            # What it saw is the stop (pressed a little past it), less the margin.
            assert lo + 0.1 - 0.05 < doc["babble"]["theta_min"][k] < lo + 0.1 + 0.02, doc["babble"]
            assert hi - 0.1 - 0.02 < doc["babble"]["theta_max"][k] < hi - 0.1 + 0.05, doc["babble"]
        assert "# the robot in the lab" in text and "# gentler babbling" in text and "# the twin's servo pty" in text
        assert doc["babble"]["du_max"] == 0.05 and doc["xm430"]["port"] == robot.info["servo_port"]
        cfg = load(robot.config)  # the daemon takes it: the safety layer's soft limits are these
        assert list(cfg.babble.theta_min) == doc["babble"]["theta_min"]
        lines = out.splitlines()
        assert lines[0].startswith("joint 1 (shoulder), servo 1: -1.8") and lines[1].startswith(
            "joint 2 (elbow), servo 2:"
        )
        assert lines[2].endswith(f"(margin 0.1 rad) -> [babble] of {robot.config}")
        assert "ready pose" in err  # the middle of the limits, which the daemon holds, moved
        assert _torque(robot.info["servo_port"]) == [0, 0]


@pytest.mark.slow
def test_a_joint_not_moved_is_refused_by_name_and_nothing_is_written(tmp_path: Path) -> None:
    with twin_robot(tmp_path) as robot:
        robot.config.write_text(CONFIG.format(port=robot.info["servo_port"]))
        before = robot.config.read_text()
        r = robot.dtxd("servo", "range", "--seconds", "0.5")
        assert r.returncode == 78, r.stderr  # a ValueError: what it saw cannot be soft limits
        (line,) = _error_lines(r)
        assert "joint 1 (shoulder) (servo 1) moved through 0.0" in line and "nothing written" in line, line
        assert robot.config.read_text() == before

        # Bad options: one line each, exit 78, nothing written, no bus opened.
        for args, problem in ((["--margin", "0.7"], "--margin"), (["--seconds", "0"], "--seconds")):
            r = robot.dtxd("servo", "range", *args)
            assert r.returncode == 78, r.stderr
            (line,) = _error_lines(r)
            assert problem in line, line
        assert robot.config.read_text() == before
        assert _torque(robot.info["servo_port"]) == [0, 0]


def test_range_without_a_config_file_is_refused_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run(
        [*DTXD, "servo", "range", "--seconds", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )
    assert r.returncode == 78, r.stderr
    (line,) = _error_lines(r)
    assert "give --config FILE" in line


def test_limits_the_daemon_would_refuse_are_not_written() -> None:
    """Stops just inside the physical range with a small margin: limits within SOFT_MARGIN of it, refused by name."""
    from dtxd.bringup_range import JointRange, check

    near_stops = [JointRange(0, 1, -1.95, 1.95, 0.05), JointRange(1, 2, -2.0, 2.0, 0.05)]
    with pytest.raises(ValueError, match=r"babble\.theta_min\[0\] = -1\.9 rad .*a larger --margin"):
        check(near_stops)
    check([JointRange(0, 1, -1.95, 1.95, 0.25), JointRange(1, 2, -2.0, 2.0, 0.05)])  # inside: accepted
