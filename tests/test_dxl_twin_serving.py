"""Issue 13, item 8: the twin answers whatever its host's Python is doing.

The host process (a daemon, here the test) holds the GIL in one long C call for a second, while
a user's script in a process of its own pings the servos through dynamixel-sdk. Served from the
twin's own process (the default) every ping is answered at once; served from a thread of the
host, as before, the pings time out until the host lets go. The measure is the longest time
without an answer, which a loaded machine stretches by milliseconds, the held GIL by a second.
"""

from __future__ import annotations

import ctypes
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dtxd.sim.dxl_bus import DxlBusTwin

ROOT = Path(__file__).resolve().parents[1]
CLIENT = """
import json, sys, time
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler
port, ph = PortHandler(sys.argv[1]), PacketHandler(2.0)
assert port.openPort()
print("ready", flush=True)
sys.stdin.readline()
start = time.monotonic()
pings, end = [], start + float(sys.argv[2])
while time.monotonic() < end:
    ok = ph.ping(port, 1)[1] == COMM_SUCCESS
    pings.append((ok, time.monotonic()))
print(json.dumps({"start": start, "end": time.monotonic(), "pings": pings}), flush=True)
"""


def _hold_the_gil(seconds: float) -> None:
    """Keep this interpreter's GIL for `seconds` s: one C call that never lets it go.

    A ctypes.PyDLL call keeps the GIL, so libc's usleep blocks every thread of this process for
    exactly that long, whatever the machine's load (a calibrated busy loop ran 0.93 s of 1.5 s
    on a loaded CI machine).
    """
    ctypes.PyDLL(None).usleep(int(seconds * 1e6))


@pytest.mark.parametrize("serve", ["process", "thread"])
def test_pings_are_answered_while_the_host_holds_the_gil(serve: str) -> None:
    with DxlBusTwin((1, 2), serve=serve) as bus:
        client = subprocess.Popen(
            [sys.executable, "-c", CLIENT, bus.port, "2.0"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        try:
            assert client.stdout.readline().strip() == "ready"
            client.stdin.write("go\n")
            client.stdin.flush()
            held = time.perf_counter()
            _hold_the_gil(1.5)
            held = time.perf_counter() - held
            run = json.loads(client.stdout.readline())
        finally:
            client.kill()
            client.wait(timeout=10)
    assert held > 1.2
    answered = [t for ok, t in run["pings"] if ok]
    silence = max(b - a for a, b in itertools.pairwise([run["start"], *answered, run["end"]]))
    if serve == "process":
        assert len(answered) > 100 and silence < 0.5, (len(answered), silence)  # a ping takes ~1 ms
    else:  # the server's thread waits for the GIL: the pings time out (34 ms each) meanwhile
        assert silence > 1.0, silence
