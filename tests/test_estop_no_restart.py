"""Issue 33, section 2 item 5: clearing the e-stop does not restart motion (ISO 13850).

It used to: the running pattern resumed at once (3 -> 6 hits within 8 s of the clear). Now an
e-stop sets the pattern to `off` and empties the schedule, targets and patterns sent while it is
engaged are refused, and after the clear the arm holds still until a new command. A daemon on
the twin in real time, commands over Zenoh as `dtxd estop` and `dtxd pattern` send them.
"""

from __future__ import annotations

import dataclasses
import time

import pytest

from dtxd.clients.client import CommandRefused, request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.task import HOLDING
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from tests.support.loopback import free_port, wait_for

ZCFG = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
QUIET = 5.0  # s after the clear: two and a half periods of the constant pattern (a hit every 2 s)


def _cfg(state: str) -> Config:
    return dataclasses.replace(Config(), daemon=DaemonConfig(pattern="constant", state_dir=state), zenoh=ZCFG)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    with running_in_thread(Daemon(_cfg(str(tmp_path_factory.mktemp("state"))), sim=True, seed=2)) as d:
        yield d


def test_a_cleared_estop_leaves_the_arm_still_until_a_new_command(daemon) -> None:
    assert wait_for(lambda: daemon.counters["hits"] >= 1, 15)  # the pattern strikes
    reply = request(ZCFG, "sim", "cmd/estop", {"estop": True})
    assert reply["estop"] is True
    status = daemon.status()
    assert status["pattern"] == "off" and status["pending_targets"] == 0
    with pytest.raises(CommandRefused, match="e-stop is engaged"):
        request(ZCFG, "sim", "cmd/target", {"volume": 1.0, "in": 1.0})
    with pytest.raises(CommandRefused, match="e-stop is engaged"):
        request(ZCFG, "sim", "cmd/pattern", {"pattern": "constant"})
    time.sleep(1.0)
    request(ZCFG, "sim", "cmd/estop", {"estop": False})
    assert wait_for(lambda: daemon.mode == "run", 5)
    hits, ticks = daemon.counters["hits"], []
    daemon.tick_listeners.append(ticks.append)
    time.sleep(QUIET)
    daemon.tick_listeners.remove(ticks.append)
    assert daemon.counters["hits"] == hits, "the clear restarted motion"
    assert all(max(rec.target) == 0.0 for rec in ticks)  # nothing asked for
    assert all(rec.mode == "run" and rec.reason == HOLDING for rec in ticks)
    # Before, the ready pose pulled the arm back from where the e-stop left it, at up to 5.4 rad/s.
    speed = max(max(abs(v) for v in rec.velocity) for rec in ticks)
    print(f"\nafter the clear: {len(ticks)} ticks, no hit, joints at most {speed:.2f} rad/s")
    assert speed < 0.2
    # A new command moves it again.
    request(ZCFG, "sim", "cmd/pattern", {"pattern": "constant"})
    assert wait_for(lambda: daemon.counters["hits"] > hits, 10) and daemon.reason != HOLDING


def test_a_latched_estop_at_start_starts_no_pattern(tmp_path) -> None:
    first = Daemon(_cfg(str(tmp_path)), sim=True)
    first.safety.estopped = True  # kept in the state folder, as a crash leaves it
    again = Daemon(_cfg(str(tmp_path)), sim=True)
    assert again.safety.estopped and again.pattern.name == "off"
