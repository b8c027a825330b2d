"""Floods of commands must not starve the control (issue 23, items 4 and 9).

A client process floods the daemon on loopback while the test counts the control task's
overruns and bus error ticks, beside an idle window of the same length in the same run. The
bridge bounds the work (a bounded queue, a rate, drops counted as `commands_dropped`), the
e-stop keeps a lane of its own, and accepted commands are logged at most a line a second.
benchmarks/fault_suite.py measures the same over 10 s windows.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from dtxd.clients.client import request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.daemon.bridge import NORMAL, Bridge, Lane
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.transport import session_config
from dtxd.wire import parse_target
from tests.support.loopback import free_port, wait_for, wait_routed

ZCFG = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
SECONDS = 5.0  # each window
DEEP = "[" * 2000 + "]" * 2000  # the costliest bad put there is: 4 KB to scan for nesting
BLOCK = zenoh.CongestionControl.BLOCK  # the client waits rather than drop: every put reaches the bridge


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    cfg = dataclasses.replace(Config(), daemon=DaemonConfig(pattern="constant", state_dir=str(state)), zenoh=ZCFG)
    with running_in_thread(Daemon(cfg, sim=True, seed=6)) as d:
        yield d


def _counts(d: Daemon) -> dict:
    c = d.counters
    return {k: c[k] for k in ("ticks", "overruns", "error_ticks", "commands_rejected", "commands_dropped")}


def _delta(before: dict, after: dict) -> dict:
    return {k: after[k] - before[k] for k in before}


def _idle(d: Daemon) -> dict:
    before = _counts(d)
    ticks = before["ticks"] + round(SECONDS * 15)
    assert wait_for(lambda: d.counters["ticks"] >= ticks, 2 * SECONDS)
    return _delta(before, _counts(d))


def _holds(idle: dict, flood: dict) -> bool:
    """The control rate held under the flood, beside the idle window just before it.

    On a quiet machine both windows are clean (the fault suite holds a flood to 2 overruns and
    no bus error tick in 10 s). The test machine's 2 cores are shared, with the flooder too, so
    the idle window counts what the machine's own load costs, and the flood may lose up to a
    fifth of the periods more; unbounded, the deep bad puts lost half of them.
    """

    def lost(w: dict) -> int:
        return w["overruns"] + w["error_ticks"]

    return lost(flood) <= 2 * lost(idle) + 0.2 * SECONDS * 15


def _flooder(key: str, rate: float, kind: str, payload: str | None = None) -> subprocess.Popen:
    """A client process flooding dtxd/sim/<key> for SECONDS, started once its session is open."""
    argv = [sys.executable, "-m", "benchmarks.flood", ZCFG.listen[0], f"dtxd/sim/{key}", str(SECONDS), str(rate), kind]
    proc = subprocess.Popen([*argv, *([payload] if payload else [])], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "flooding"
    return proc


@pytest.fixture
def slow_bridge():
    """A Bridge whose normal lane holds 8 and handles one, then one a minute; e-stops as the daemon's."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="bridge-loop", daemon=True)
    thread.start()
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    handlers = {"cmd/target": lambda p: {"hits": len(parse_target(p))}, "cmd/estop": lambda p: {"estop": True}}
    bridge = Bridge(cfg, "slow", loop, handlers, dict, normal=Lane(queue=8, rate=1 / 60, burst=1))
    bridge.open()  # Zenoh's calls, not the loop's
    yield cfg, bridge
    loop.call_soon_threadsafe(bridge.close)
    loop.call_soon_threadsafe(loop.stop)
    thread.join(5)


def test_past_its_bound_a_command_is_dropped_counted_and_a_get_told_but_the_estop_goes_on(slow_bridge) -> None:
    cfg, bridge = slow_bridge
    with zenoh.open(session_config(cfg, client=True)) as s:
        assert wait_routed(s, "dtxd/slow/cmd/target")
        for _ in range(50):
            s.put("dtxd/slow/cmd/target", b'{"v": 1, "volume": 1, "in": 1}', congestion_control=BLOCK)
        assert wait_for(lambda: bridge.accepted == 1 and bridge.dropped >= 50 - 1 - 8, 5), bridge.dropped
        # 1 handled at once, 8 waiting; if the loop took that one only after the lane had filled,
        # its place is free again: one more put takes it, or is dropped.
        s.put("dtxd/slow/cmd/target", b'{"v": 1, "volume": 1, "in": 1}', congestion_control=BLOCK)
        assert wait_for(lambda: bridge.intake.waiting == 8 and bridge.dropped + 8 == 50, 5), bridge.dropped
        # Generous timeouts: on a loaded machine a reply can take seconds, and Zenoh's own timeout
        # error is no "busy".
        (reply,) = s.get("dtxd/slow/cmd/target", payload=b'{"v": 1, "volume": 1, "in": 1}', timeout=15.0)
        assert reply.err is not None and "busy" in reply.err.payload.to_bytes().decode(), reply.err.payload.to_bytes()
        (reply,) = s.get("dtxd/slow/cmd/estop", payload=b'{"v": 1, "estop": true}', timeout=15.0)
        assert reply.ok is not None  # its own lane: the full one does not hold it up
    assert bridge.accepted == 1 + 1  # the one the bucket let through, and the e-stop


def test_a_status_document_costs_well_under_a_millisecond(daemon) -> None:
    n = 200
    started = time.perf_counter()
    for _ in range(n):
        json.dumps(daemon.status())
    assert (time.perf_counter() - started) / n < 1e-3


@pytest.mark.slow
def test_bad_puts_at_3000_a_second_neither_slow_the_control_nor_delay_the_estop(daemon) -> None:
    idle = _idle(daemon)
    before = _counts(daemon)
    started = time.monotonic()
    proc = _flooder("cmd/target", 3000, "put", DEEP)
    try:
        time.sleep(1.0)  # well into the flood
        asked = time.monotonic()
        assert request(ZCFG, "sim", "cmd/estop", {"estop": True})["estop"] is True
        estop_s = time.monotonic() - asked
        request(ZCFG, "sim", "cmd/estop", {"estop": False})
        assert proc.wait(timeout=SECONDS + 30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    flood, took = _delta(before, _counts(daemon)), time.monotonic() - started
    assert estop_s < 1.0, f"the e-stop took {estop_s:.2f} s under the flood"
    assert _holds(idle, flood), (idle, flood)
    # Bounded: what was handled fits the normal lane's rate; the rest was dropped unread, and counted.
    assert 0 < flood["commands_rejected"] <= NORMAL.rate * took + NORMAL.burst, flood
    assert flood["commands_dropped"] > 0.5 * 3000 * SECONDS, flood
    assert wait_for(lambda: daemon.bridge.waiting == 0, 10)  # what it left queued is handled in seconds
    assert wait_for(lambda: daemon.mode == "run", 5)


@pytest.mark.slow
def test_status_queries_at_40_a_second_do_not_slow_the_control(daemon) -> None:
    idle = _idle(daemon)
    before = _counts(daemon)
    proc = _flooder("status", 40, "get")
    assert proc.wait(timeout=SECONDS + 30) == 0
    flood = _delta(before, _counts(daemon))
    assert _holds(idle, flood), (idle, flood)
    assert flood["commands_dropped"] == 0  # 40 a second is well inside the bound


def _lines(caplog, *starts: str) -> list[str]:
    """The daemon's log lines that start with any of `starts`, or sum up more of them ("12 more ...")."""
    messages = [r.getMessage() for r in caplog.records if r.name == "dtxd"]
    return [m for m in messages if m.startswith(starts) or m.split(" ", 1)[-1].startswith(starts)]


def test_a_thousand_pattern_changes_a_second_log_a_few_lines(daemon, caplog) -> None:
    caplog.set_level(logging.INFO, logger="dtxd")
    accepted = daemon.bridge.accepted
    started = time.monotonic()
    with zenoh.open(session_config(ZCFG, client=True)) as s:
        assert wait_routed(s, "dtxd/sim/cmd/pattern")
        for i in range(1000):
            payload = json.dumps({"v": 1, "pattern": ("constant", "random")[i % 2], "seed": i})
            s.put("dtxd/sim/cmd/pattern", payload, congestion_control=zenoh.CongestionControl.BLOCK)
    # The last summary comes a second after the flood's last line at most.
    assert wait_for(lambda: any("more commands on cmd/pattern" in m for m in caplog.messages), 3)
    took = time.monotonic() - started
    lines = _lines(caplog, "pattern ", "more commands on cmd/pattern")
    handled = daemon.bridge.accepted - accepted
    assert handled > 100 and len(lines) <= 2 + 2 * took, lines  # one line and one summary a second
    request(ZCFG, "sim", "cmd/pattern", {"pattern": "constant"})


def test_estop_toggles_log_a_few_lines_and_the_last_state_is_named(daemon, caplog) -> None:
    caplog.set_level(logging.INFO, logger="dtxd")
    started = time.monotonic()
    with zenoh.open(session_config(ZCFG, client=True)) as s:
        assert wait_routed(s, "dtxd/sim/cmd/estop")
        # Paced within the e-stop lane's rate: faster, an engage supersedes the clears queued
        # before it (issue 33), and the arm stays stopped instead of toggling.
        for i in range(160):
            payload = json.dumps({"v": 1, "estop": i % 2 == 0})
            s.put("dtxd/sim/cmd/estop", payload, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1 / 40)
    assert wait_for(lambda: any("more commands on cmd/estop" in m for m in caplog.messages), 3)
    assert wait_for(lambda: any("more mode changes" in m for m in caplog.messages), 3)
    took = time.monotonic() - started
    commands = _lines(caplog, "e-stop ", "more commands on cmd/estop")
    modes = _lines(caplog, "mode ", "more mode changes")
    assert len(commands) <= 2 + 2 * took and len(modes) <= 2 + 2 * took, (commands, modes)
    assert "(the last: e-stop" in commands[-1]  # the state the toggles ended in
    assert "(the last: mode" in modes[-1]
    request(ZCFG, "sim", "cmd/estop", {"estop": False})
    assert wait_for(lambda: daemon.mode == "run", 5)
