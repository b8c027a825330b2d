"""Issue 33, section 2 item 2: an e-stop no flood can block.

Malformed e-stops at 500 a second used to fill the e-stop's lane (64 places, 50 a second), so
the operator's `dtxd estop` was refused "busy" 5 times out of 5 and the arm stayed in `run`.
Now they are dropped in Zenoh's callback, before they take a place, and counted
(`estop_malformed` in status); an engage also supersedes the clears queued before it. A daemon
on the twin, a flooder process on loopback, the operator's e-stops from a session of their own.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys
import time

import pytest
import zenoh

from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.daemon.bridge import NORMAL, Intake, Lane
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.transport import session_config
from dtxd.wire import dumps
from tests.support.loopback import free_port, wait_for, wait_routed

ZCFG = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
MALFORMED = '{"v":1,"estop":"x"}'
RATE, SECONDS, PRESSES = 500.0, 12.0, 20


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """The twin's daemon, no pattern, its e-stop in a folder of its own."""
    settings = DaemonConfig(pattern="off", state_dir=str(tmp_path_factory.mktemp("state")))
    with running_in_thread(Daemon(dataclasses.replace(Config(), daemon=settings, zenoh=ZCFG), sim=True)) as d:
        yield d


def _press(s: zenoh.Session, engage: bool) -> tuple[dict, float]:
    """The operator's e-stop (the payload `dtxd estop` sends) as a get: its reply and how long it took."""
    started = time.monotonic()
    (reply,) = list(s.get("dtxd/sim/cmd/estop", payload=dumps({"estop": engage}), timeout=5.0))
    took = time.monotonic() - started
    assert reply.ok is not None, reply.err.payload.to_bytes()
    return json.loads(reply.ok.payload.to_bytes()), took


def test_under_500_malformed_estops_a_second_every_operator_estop_engages_within_a_period(daemon) -> None:
    period = 1.0 / daemon.trained.rate
    ticks: list[tuple[float, str]] = []
    # Each tick's own time (its read and write come first, then the plan): the UNIX clock.
    daemon.tick_listeners.append(lambda record: ticks.append((record.time, record.mode)))
    argv = [sys.executable, "-m", "benchmarks.flood", ZCFG.listen[0], "dtxd/sim/cmd/estop", str(SECONDS), str(RATE)]
    proc = subprocess.Popen([*argv, "put", MALFORMED], stdout=subprocess.PIPE, text=True)
    replies, engaged_after = [], []
    try:
        assert proc.stdout.readline().strip() == "flooding"
        with zenoh.open(session_config(ZCFG, client=True)) as s:
            assert wait_routed(s, "dtxd/sim/cmd/estop")
            time.sleep(1.5)  # well into the flood: the lane would be full by now
            before, started = daemon.counters.get("estop_malformed", 0), time.monotonic()
            for _ in range(PRESSES):
                sent = time.time()
                doc, took = _press(s, True)
                assert doc["estop"] is True and daemon.safety.estopped
                replies.append(took)
                assert wait_for(lambda sent=sent: any(t >= sent and m == "estop" for t, m in ticks), 2)
                engaged_after.append(min(t for t, m in ticks if t >= sent and m == "estop") - sent)
                assert _press(s, False)[0]["estop"] is False
                assert wait_for(lambda: daemon.mode == "run", 2)
            flooded, pressing = daemon.counters["estop_malformed"] - before, time.monotonic() - started
    finally:
        proc.wait(SECONDS + 10)
    assert len(replies) == PRESSES
    # Engaged when the reply comes (in memory, before the file), zero torque written at the next tick.
    assert max(replies) < period, f"replies took {max(replies) * 1e3:.1f} ms at most"
    assert max(engaged_after) < period, f"the estop tick came {max(engaged_after) * 1e3:.1f} ms after at most"
    assert pressing < SECONDS - 2.0  # the presses were all made under the flood
    assert flooded > 0.5 * RATE * pressing, (flooded, pressing)  # which went on meanwhile, counted
    status = daemon.status()["counters"]
    assert status["estop_malformed"] >= flooded and status["commands_dropped"] == 0
    print(
        f"\n{PRESSES} e-stops under {RATE:g}/s malformed: reply max {max(replies) * 1e3:.1f} ms,"
        f" estop tick max {max(engaged_after) * 1e3:.1f} ms after the press; {flooded} malformed counted"
    )


def test_an_engage_supersedes_the_clears_queued_before_it_so_a_full_lane_cannot_hold_it() -> None:
    """A lane full of valid clears (a client gone wrong): the engage that comes after them takes their place."""
    loop = asyncio.new_event_loop()
    handled, told = [], []
    try:
        intake = Intake(loop, lambda *item: handled.append(item), NORMAL, Lane(queue=4, rate=50.0, burst=16))
        intake.on_superseded = lambda name, query: told.append(query)
        clear, engage = dumps({"estop": False}), dumps({"estop": True})
        for i in range(4):
            assert intake.offer("cmd/estop", lambda: clear, f"query {i}" if i % 2 else None, False)
        assert not intake.offer("cmd/estop", lambda: clear, None, False)  # full: a clear is dropped
        assert intake.offer("cmd/estop", lambda: engage, None, True)
        assert intake.offer("cmd/estop", lambda: clear, None, False)  # after it: queued, handled after it
        assert intake.waiting == 2 and intake.superseded == 4 and told == ["query 1", "query 3"]
        loop.run_until_complete(asyncio.sleep(0.01))  # the drain the offers asked for
    finally:
        loop.close()
    assert [payload for _, payload, _ in handled] == [engage, clear]
