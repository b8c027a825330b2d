"""A `dtxd twin` robot in a process of its own, and the builder's commands against it (bring-up tests)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

DTXD = [sys.executable, "-m", "dtxd.cli"]


class TwinRobot:
    """A running `dtxd twin` in `folder`: its addresses, and a config naming only the servo port and mic."""

    def __init__(self, folder: Path, info: dict) -> None:
        self.folder, self.info = folder, info
        self.env = os.environ | info["environment"]
        self.config = folder / "dtxd.toml"
        self.config.write_text(f'[xm430]\nport = "{info["servo_port"]}"\n[mic]\ndevice = "{info["mic_device"]}"\n')

    def dtxd(self, *args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
        """One builder's command with this robot's config, to its end."""
        cmd = [*DTXD, "--config", str(self.config), *args]
        return subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout, **kw)

    def hands(self, *args: str) -> str:
        """One of the builder's actions on the robot (`dtxd twin DIR --sweep` ...): its answer."""
        r = subprocess.run(
            [*DTXD, "twin", str(self.folder / "twin"), *args], capture_output=True, text=True, timeout=30
        )
        assert r.returncode == 0, r.stdout + r.stderr
        return r.stdout.strip()

    def joints(self) -> dict[str, float]:
        """Where the joints are, as the builder sees them (rad)."""
        words = self.hands("--joints").split()[1:]
        return {words[k]: float(words[k + 1]) for k in range(0, len(words), 2)}


@contextlib.contextmanager
def twin_robot(folder: Path, *args: str) -> Iterator[TwinRobot]:
    """`dtxd twin FOLDER/twin --no-camera ARGS...` until the block ends (SIGTERM, as a builder's Ctrl-C)."""
    proc = subprocess.Popen(
        [*DTXD, "twin", str(folder / "twin"), "--no-camera", *args], stdout=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line, f"dtxd twin exited with {proc.wait(timeout=30)}"
        yield TwinRobot(folder, json.loads(line))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
