"""Issue 32, "Bring-up": `dtxd watch` shows the joint angles, from a daemon on the twin.

`dtxd --sim` runs the daemon on the twins; `dtxd watch` in a process of its own follows it. Each
control line carries the angles of the newest `state` sample, in rad; `state` gives no line of
its own.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.loopback import free_port, wait_for

DTXD = [sys.executable, "-m", "dtxd.cli"]
ANGLE = re.compile(r"  angle \[([+-]\d+\.\d\d), ([+-]\d+\.\d\d)\] rad  ")


def _status(cfg: Path) -> bool:
    return subprocess.run([*DTXD, "--config", str(cfg), "status"], capture_output=True, timeout=60).returncode == 0


@pytest.mark.slow
@pytest.mark.cores(2)  # the daemon on the wall clock, and the watcher
def test_watch_lines_carry_the_joint_angles(tmp_path: Path) -> None:
    cfg = tmp_path / "dtxd.toml"  # the shipped default model, on the twins
    cfg.write_text(f'[daemon]\nstate_dir = "state"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    daemon = subprocess.Popen(
        [*DTXD, "--config", str(cfg), "--sim"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        assert wait_for(lambda: daemon.poll() is not None or _status(cfg), 120) and daemon.poll() is None
        r = subprocess.run(
            [*DTXD, "--config", str(cfg), "watch", "--seconds", "4"], capture_output=True, text=True, timeout=120
        )
        assert r.returncode == 0, r.stderr
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=30)
    ticks = [line for line in r.stdout.splitlines() if line.startswith("tick ")]
    assert len(ticks) > 15, r.stdout[-2000:]
    angles = [ANGLE.search(line) for line in ticks[1:]]  # the first may come before any state
    assert all(angles), [line for line, m in zip(ticks[1:], angles, strict=True) if not m][:3]
    values = [(float(m.group(1)), float(m.group(2))) for m in angles]
    assert all(-2.0 <= a <= 2.0 and -2.5 <= b <= 2.5 for a, b in values)  # within the arm's physical range
    assert len(set(values)) > 1  # they follow the arm as it drums
