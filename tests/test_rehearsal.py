"""The robot's whole start-up, rehearsed against twins that hand the daemon nothing but addresses (issue 32).

`dtxd twin DIR` runs the world and serves a servo pty, an ALSA microphone and the camera's
frames on a socket, in a process of its own. Every step after it is the builder's command as
docs/install.md gives it, with plain `dtxd` (no `--sim`) and a config that names only those
addresses: servo setup, zero, a direction check (jog), range capture, a refused start without a background,
background capture, collect, calibrate, train, and runs of the shipped default (with the camera served but not
needed) and of the freshly trained 3+ (from the captured background), with e-stop and play.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dtxd.control import background
from tests.support.loopback import free_port, wait_for

DTXD = [sys.executable, "-m", "dtxd.cli"]
DUET = Path(__file__).parents[1] / "docs" / "examples" / "wadaiko-duet.mid"
SUMMARY = re.compile(r"asked (\d+), landed (\d+) \(\+-1 step\), unrequested (\d+)")


class Robot:
    """A `dtxd twin` process in `folder` and the builder's config naming its addresses."""

    def __init__(self, folder: Path, proc: subprocess.Popen, info: dict, port: int) -> None:
        self.folder, self.proc, self.info = folder, proc, info
        self.env = os.environ | info["environment"]  # the system's ALSA configuration: where the microphone is
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.config = folder / "dtxd.toml"
        self.said = ""  # the last refused status's stderr
        self.config.write_text(
            f'[xm430]\nport = "{info["servo_port"]}"\n'
            f'[mic]\ndevice = "{info["mic_device"]}"\n'
            f'[d435]\nserial = "{info["camera"]}"\n'
            '[daemon]\nstate_dir = "state"\n'
            f'[zenoh]\nlisten = ["{self.endpoint}"]\n'
        )

    def dtxd(self, *args: str, config: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
        """One builder's command, to its end."""
        cmd = [*DTXD, "--config", str(config or self.config), *args]
        return subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout)

    def start(self, *args: str, config: Path | None = None) -> subprocess.Popen:
        """`dtxd run ...` in the background, its stderr in a file beside the config."""
        log = open(self.folder / f"run-{time.monotonic_ns()}.log", "w+")  # noqa: SIM115 (closed in stop())
        cmd = [*DTXD, "--config", str(config or self.config), "run", *args]
        proc = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT, text=True)
        proc.log = log
        return proc

    def status(self) -> dict | None:
        """The running daemon's status, or None while it does not answer."""
        r = self.dtxd("status", timeout=30)
        self.said = r.stderr.strip() if r.returncode else ""
        return json.loads(r.stdout) if r.returncode == 0 else None


def stop(proc: subprocess.Popen) -> str:
    """SIGTERM, as systemctl stop sends; the run's whole log."""
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    proc.log.seek(0)
    return proc.log.read()


def f1_of(log: str) -> tuple[float, str]:
    """F1 within +-1 tick from the run's closing summary: hits asked, landed and unrequested."""
    m = SUMMARY.search(log)
    assert m, log[-3000:]
    asked, landed, unrequested = map(int, m.groups())
    precision, recall = landed / max(1, landed + unrequested), landed / max(1, asked)
    return (2 * precision * recall / (precision + recall) if landed else 0.0), m.group(0)


@pytest.fixture(scope="module")
def robot(tmp_path_factory) -> Iterator[Robot]:
    folder = tmp_path_factory.mktemp("robot")
    proc = subprocess.Popen([*DTXD, "twin", str(folder / "twin")], stdout=subprocess.PIPE, text=True)
    try:
        info = json.loads(proc.stdout.readline())  # the addresses, once every device is up
        yield Robot(folder, proc, info, free_port())
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def wait_run(robot: Robot, proc: subprocess.Popen, seconds: float = 60) -> dict:
    """Until the daemon answers in mode run; its status."""
    seen: list[dict] = []

    def running() -> bool:
        s = robot.status() if proc.poll() is None else None
        seen[:] = [s] if s else []
        return proc.poll() is not None or (bool(s) and s["mode"] == "run")

    wait_for(running, seconds)
    if not seen:
        proc.log.seek(0)
        pytest.fail(f"no mode run (exit {proc.poll()}; status: {robot.said}):\n{proc.log.read()[-3000:]}")
    return seen[0]


@pytest.mark.slow
@pytest.mark.cores(2)  # the twin robot and a daemon, both on the wall clock
def test_the_robots_start_up_runs_end_to_end_against_a_twin_that_serves_only_addresses(robot: Robot) -> None:
    # Bring-up of the servos: they are found and set up, and the held pose becomes 0 rad.
    r = robot.dtxd("servo", "setup", "--ids", "1,2")
    assert r.returncode == 0, r.stderr
    r = robot.dtxd("servo", "zero")
    assert r.returncode == 0, r.stderr
    assert tomllib.loads(robot.config.read_text())["xm430"]["zero_position"] == 2048

    # The shipped default (a 1-) runs with the camera served and the camera extra installed: it
    # needs no image, so it neither opens the camera nor asks for a background.
    daemon = robot.start("--pattern", "constant")
    try:
        status = wait_run(robot, daemon)
        assert status["model"]["type"] == "1-", status
        time.sleep(30)  # the paper's Constant targets, one every 2 s
        r = robot.dtxd("pattern", "off")
        assert r.returncode == 0, r.stderr
        r = robot.dtxd("play", str(DUET), "--part", "left:wadaiko", timeout=90)
        assert r.returncode == 0, r.stderr + r.stdout
        r = robot.dtxd("estop")
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: (s := robot.status()) is not None and s["mode"] == "estop", 10)
        r = robot.dtxd("estop", "--clear")
        assert r.returncode == 0, r.stderr
    finally:
        log = stop(daemon)
    assert "opened 640x480" not in log, "the camera was opened for a model that needs no image"
    f1, line = f1_of(log)
    print(f"shipped default on the twin robot: {line}, F1 {f1:.2f}")
    assert f1 >= 0.9, line

    # The builder's own robot from here on: a config of its own (the shipped default keeps the shipped one).
    own = robot.folder / "own.toml"
    own.write_text(robot.config.read_text())

    # Direction check: a small pulse each way on each joint, torque off after each.
    r = robot.dtxd("servo", "jog", "--yes", config=own)
    assert r.returncode == 0, r.stderr
    # Range capture: torque off, the builder's hands take each joint to its stops; the soft limits
    # the babbling and the safety layer use are what it saw, less the margin.
    ranging = subprocess.Popen(
        [*DTXD, "--config", str(own), "servo", "range", "--seconds", "14"],
        env=robot.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(2.0)  # it has the bus: the builder starts moving the arm
    assert robot.dtxd("twin", str(robot.folder / "twin"), "--sweep").returncode == 0
    _, err = ranging.communicate(timeout=60)
    assert ranging.returncode == 0, err
    babble = tomllib.loads(own.read_text())["babble"]
    assert all(lo < -1.0 and hi > 1.0 for lo, hi in zip(babble["theta_min"], babble["theta_max"], strict=True)), babble

    # A model that sees images refuses to start without the robot's own background, naming the command.
    r = robot.dtxd("collect", "--steps", "450", "--out", str(robot.folder / "babble.zarr"), config=own)
    assert r.returncode == 69 and background.COMMAND in r.stderr, r.stderr

    # Background capture: the arm lifted out of view, the median of 30 frames, stored in the state folder.
    assert robot.dtxd("twin", str(robot.folder / "twin"), "--arm", "out").returncode == 0
    r = robot.dtxd("camera", "background", "--yes", config=own)
    assert robot.dtxd("twin", str(robot.folder / "twin"), "--arm", "in").returncode == 0
    assert r.returncode == 0, r.stderr
    stored = robot.folder / "state" / "background-wadaiko.png"
    meta = json.loads(stored.with_suffix(".json").read_text())
    assert meta["frames"] == 30 and meta["moving"] == 0.0 and meta["versions"]["python"]

    # The paper's data collection, calibration and training, on this robot's own data.
    r = robot.dtxd("collect", "--steps", "450", "--out", str(robot.folder / "babble.zarr"), config=own)
    assert r.returncode == 0, r.stderr
    from dtxd.dataset import open_run

    run = open_run(robot.folder / "babble.zarr")
    assert run.attrs["n_steps"] >= 400 and not run.attrs["sim"]
    # The dataset keeps the captured background, not one the twin made.
    assert np.array_equal(run.background, background.load(_cfg(own)))
    r = robot.dtxd("calibrate", str(robot.folder / "babble.zarr"), config=own)
    assert r.returncode == 0, r.stderr
    models = robot.folder / "models"
    r = robot.dtxd(
        "train", str(robot.folder / "babble.zarr"), "--type", "3+", "--epochs", "2", "--out", str(models), config=own
    )
    assert r.returncode == 0, r.stderr
    _set(own, "daemon", "model", str(models / "dtxnet-3+.pt"))

    # The 3+ runs through the camera, against the captured background.
    daemon = robot.start("--pattern", "constant", config=own)
    try:
        status = wait_run(robot, daemon)
        assert status["model"]["type"] == "3+", status
        time.sleep(8)
    finally:
        log = stop(daemon)
    assert "opened 640x480" in log and "Traceback" not in log, log[-3000:]
    assert "time in mode" in log and "run " in log.split("time in mode")[-1], log[-2000:]


def _cfg(path: Path):
    from dtxd.config import load

    return load(path)


def _set(path: Path, section: str, key: str, value: str) -> None:
    """One key into the builder's TOML file, keeping the rest."""
    import tomlkit

    doc = tomlkit.parse(path.read_text())
    doc.setdefault(section, tomlkit.table())[key] = value
    path.write_text(tomlkit.dumps(doc))
