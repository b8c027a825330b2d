"""A port that another program holds is named with that program, and `dtxd scan` finding nothing exits 69 (issue 32)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dtxd.config import ZenohConfig
from dtxd.daemon.bridge import Bridge
from dtxd.drivers.xm430_port import PortInUse, open_port
from dtxd.transport import BridgeError
from tests.support.loopback import free_port

HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY)
fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as pyserial's exclusive=True, as a serial monitor may
print("held", flush=True)
time.sleep(60)
"""
HOLD_PORT = """
import socket, sys, time
s = socket.socket()
s.bind(("127.0.0.1", int(sys.argv[1])))
s.listen()
print("held", flush=True)
time.sleep(60)
"""


def _holder(code: str, arg: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", code, arg], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.fixture
def pty() -> str:
    main, tty = os.openpty()
    yield os.ttyname(tty)
    os.close(main)
    os.close(tty)


def test_a_servo_port_another_program_locks_is_named_with_its_pid(pty: str) -> None:
    proc = _holder(HOLD_LOCK, pty)
    try:
        with pytest.raises(PortInUse, match=rf"servo port {pty} is in use by pid {proc.pid} \(.*python.* -c"):
            open_port(pty, 57600)
    finally:
        proc.kill()
        proc.wait()


def test_a_zenoh_endpoint_another_program_listens_on_is_named_and_not_called_a_dtxd() -> None:
    port = free_port()
    proc = _holder(HOLD_PORT, str(port))
    loop = asyncio.new_event_loop()
    try:
        bridge = Bridge(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), "sim", loop, {}, dict)
        with pytest.raises(BridgeError) as err:
            bridge.open()
        said = str(err.value)
        assert said.startswith(f"tcp/127.0.0.1:{port} is in use by another program: pid {proc.pid} ("), said
    finally:
        proc.kill()
        proc.wait()
        loop.close()


def test_scan_that_finds_no_servo_exits_69_naming_what_it_tried(pty: str, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "dtxd.cli", "--config", str(tmp_path / "none.toml"), "scan", "--port", pty]
    cmd += ["--baud", "57600"]
    (tmp_path / "none.toml").write_text("")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 69, done.stderr
    assert f"no servos answered on {pty} at 57600 bit/s" in done.stderr.strip().splitlines()[-1]
