"""A second program that reads the servo port without taking its lock: it steals the servos' replies.

This is what a user's stray script, `cat /dev/ttyUSB0` or a serial monitor does to the bus. The
driver then loses replies, or finds the port ready to read and nothing there, which pyserial
reports as an unplugged adapter ("device reports readiness to read but returned no data").
`RawReader(port)` runs it in a process of its own, as such a program would be;
`python -m dtxd.sim.dxl_reader PORT` is that process.
"""

from __future__ import annotations

import contextlib
import os
import select
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT = 20.0  # s for the reader's process to open the port, on a loaded machine


class RawReader:
    """Reads `port` in another process until closed (a context manager)."""

    def __init__(self, port: str) -> None:
        self.port = port
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> RawReader:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Returns once the reader has the port open."""
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "dtxd.sim.dxl_reader", self.port],
            stdout=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            cwd=ROOT,  # `-m` puts the working folder first on sys.path: this project's `sim`
        )
        ready, _, _ = select.select([self._proc.stdout], [], [], START_TIMEOUT)
        line = self._proc.stdout.readline().strip() if ready else ""
        if line != "open":
            self.close()
            raise RuntimeError(f"the raw reader could not open {self.port}: {line or 'no answer'}")

    def close(self) -> None:
        """Stop reading (kill the process); idempotent."""
        if self._proc is not None:
            with contextlib.suppress(ProcessLookupError):
                self._proc.kill()
            self._proc.wait(timeout=10)
            self._proc.stdout.close()
            self._proc = None


def steal(port: str) -> None:
    """Read whatever arrives on `port`, as fast as it arrives, forever; ends when the port goes away."""
    fd = os.open(port, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)  # no lock taken: that is the fault
    print("open", flush=True)
    while True:
        select.select([fd], [], [])
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:  # the driver took the bytes first
            continue
        except OSError:  # unplugged
            return
        # Nothing: the driver took the bytes first (pyserial sets VMIN 0 for everyone on the
        # tty), or the adapter is gone, when the path no longer leads to this device.
        if not data and not _same_device(port, fd):
            return


def _same_device(port: str, fd: int) -> bool:
    try:
        return os.stat(port).st_rdev == os.fstat(fd).st_rdev
    except OSError:
        return False


if __name__ == "__main__":
    try:
        steal(sys.argv[1])
    except OSError as exc:
        print(f"{exc}", flush=True)
        sys.exit(1)
