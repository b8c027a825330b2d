"""Time across machines (issue 26): the daemon measures a sender's clock NTP-style and maps its "at" times.

One daemon on the twin, in this process, whose wall clock is shifted by +0.3 s
(`clock_offset`, `dtxd run --sim --clock-offset 0.3`), without the camera twin (the shipped 1-
needs no image). The senders are real Zenoh queryables on dtxd/clock/<sender>: `dtxd play`'s
own (`ClockServer`), or ones whose clock is off by a known amount, or slow.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from dtxd.cli import main
from dtxd.clients.client import ClientError, clock_of, request, status_all
from dtxd.clients.play import ClockServer
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.task import SLEW, LockstepClock, WallClock
from dtxd.daemon.bridge import CLOCK_BURST
from dtxd.daemon.clocks import Wall
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.drivers.d435_config import D435Config
from dtxd.transport import session_config
from dtxd.wire import clock_offset, dumps
from tests.support.loopback import free_port, wait_for

PORT = free_port()
ZCFG = ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",))
INJECTED = 0.3  # s


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    cfg = dataclasses.replace(
        Config(), daemon=DaemonConfig(pattern="off", state_dir=str(state)), zenoh=ZCFG, d435=D435Config(enabled=False)
    )
    with running_in_thread(Daemon(cfg, sim=True, seed=5, clock_offset=INJECTED)) as d:
        yield d


@pytest.fixture
def session():
    with zenoh.open(session_config(ZCFG, client=True)) as s:
        yield s


class SkewedClock:
    """A sender whose wall clock reads `skew` s off this machine's, answering after `delay` s."""

    def __init__(self, session: zenoh.Session, sender: str, skew: float = 0.0, delay: float = 0.0) -> None:
        self.key, self.skew, self.delay, self.asked = f"dtxd/clock/{sender}", skew, delay, 0
        self._q = session.declare_queryable(self.key, self._answer, complete=True)

    def _answer(self, query: zenoh.Query) -> None:
        self.asked += 1
        if self.delay:
            time.sleep(self.delay)  # a slow sender (on this queryable's own Zenoh thread)
        query.reply(self.key, dumps({"time": time.time() + self.skew}))
        query.drop()

    def close(self) -> None:
        self._q.undeclare()


def _sync(sender: str) -> dict:
    return request(ZCFG, "sim", "cmd/sync", {"sender": sender})


def test_an_injected_offset_is_measured_back_within_its_uncertainty(daemon, session) -> None:
    clock = ClockServer(session, "alice")  # the queryable `dtxd play` declares
    try:
        reply = _sync("alice")
    finally:
        clock.close()
    assert abs(reply["offset"] - INJECTED) <= reply["uncertainty"], reply
    assert 0 < reply["uncertainty"] < 0.01 and reply["exchanges"] == 8 and clock.answered == 8
    status = daemon.status()["clock"]
    assert status["injected_offset"] == INJECTED
    assert status["senders"]["alice"]["offset"] == reply["offset"]
    assert status["senders"]["alice"]["uncertainty"] == reply["uncertainty"]
    assert 0 <= status["senders"]["alice"]["age"] < 5


def test_a_sender_whose_own_clock_is_off_is_measured_too(daemon, session) -> None:
    clock = SkewedClock(session, "late-laptop", skew=-1.25)  # 1.25 s behind this machine
    try:
        reply = _sync("late-laptop")
    finally:
        clock.close()
    assert abs(reply["offset"] - (INJECTED + 1.25)) <= reply["uncertainty"], reply


def test_at_times_land_on_the_daemons_clock_with_the_senders_offset(daemon, session) -> None:
    clock = SkewedClock(session, "bob", skew=-1.0)  # bob's clock: 1 s behind, the daemon's 0.3 s ahead
    try:
        _sync("bob")
        # 5 s from now on each sender's own clock: bob's reads time.time() - 1, carol's (never synced) is taken
        # as the daemon's own.
        for sender, skew in (("bob", -1.0), ("carol", INJECTED)):
            asked = time.monotonic()
            now = time.time() + skew  # read after `asked`: bob's request must not age carol's clock reading
            request(ZCFG, "sim", "cmd/target", {"sender": sender, "volume": 1.0, "at": now + 5.0})
            answered = time.monotonic()
            [hit] = [t for t in daemon.timeline.pending(asked) if t.sender == sender]
            assert asked + 5.0 - 0.01 <= hit.time <= answered + 5.0 + 0.01, (sender, hit.time - asked)
    finally:
        clock.close()
        for sender in ("bob", "carol"):
            request(ZCFG, "sim", "cmd/clear", {"sender": sender})
    # A sender that never synced is taken to share the daemon's clock: this machine's "now + 5" is 4.7 s away there.
    asked = time.monotonic()
    request(ZCFG, "sim", "cmd/target", {"sender": "dave", "volume": 1.0, "at": time.time() + 5.0})
    [hit] = [t for t in daemon.timeline.pending(asked) if t.sender == "dave"]
    assert hit.time - asked == pytest.approx(5.0 - INJECTED, abs=0.05)
    request(ZCFG, "sim", "cmd/clear", {"sender": "dave"})


def test_a_sync_that_waits_for_a_slow_sender_blocks_no_other_command(daemon, session) -> None:
    with zenoh.open(session_config(ZCFG, client=True)) as slow_side:
        clock = SkewedClock(slow_side, "slow", delay=0.3)  # 8 queries: 2.4 s
        got: dict = {}
        syncing = threading.Thread(target=lambda: got.update(_sync("slow")))
        t0 = time.monotonic()
        syncing.start()
        try:
            assert wait_for(lambda: clock.asked >= 1, 5)
            for _ in range(3):  # answered at once while the sync waits
                asked = time.monotonic()
                assert request(ZCFG, "sim", "status", None)["mode"] in ("run", "safe")
                assert time.monotonic() - asked < 0.5
            assert syncing.is_alive()
            syncing.join(10)
        finally:
            clock.close()
    assert time.monotonic() - t0 >= 8 * 0.3 and got["exchanges"] == 8
    assert abs(got["offset"] - INJECTED) <= got["uncertainty"]  # slow, yet symmetric enough to hold


def test_a_sender_that_does_not_answer_is_refused_with_one_line(daemon, session) -> None:
    with pytest.raises(ClientError, match=r"no reply from dtxd/clock/nobody within 0.5 s"):
        _sync("nobody")
    with zenoh.open(session_config(ZCFG, client=True)) as mute_side:
        clock = SkewedClock(mute_side, "mute", delay=1.0)  # past the daemon's 0.5 s
        t0 = time.monotonic()
        try:
            with pytest.raises(ClientError, match="no reply from dtxd/clock/mute"):
                _sync("mute")
        finally:
            clock.close()
    assert time.monotonic() - t0 < 2.0
    with pytest.raises(ClientError, match='needs "sender"'):
        request(ZCFG, "sim", "cmd/sync", {})
    assert "nobody" not in daemon.status()["clock"]["senders"]


def test_the_daemons_clock_queryable_gives_its_offset_and_status_all_shows_it(daemon, session) -> None:
    offset, uncertainty = clock_of(session, "sim")
    assert abs(offset - INJECTED) <= uncertainty < 0.01
    [row] = status_all(ZCFG)
    assert row["robot"] == "sim" and row["mode"] == "run" and row["model"] == "1-"
    assert abs(row["offset"] - INJECTED) <= row["uncertainty"]
    assert row["tick"] >= 0 and -0.05 < row["tick_age"] < 1.0  # tick 0 is the first; its time is on the daemon's clock


def test_a_clock_that_is_busy_is_asked_again_and_still_gives_its_offset(daemon, session) -> None:
    asked = [session.get("dtxd/sim/clock", timeout=5.0) for _ in range(2 * CLOCK_BURST)]  # all at once
    replies = [next(iter(a)) for a in asked]
    assert any(r.ok is None and "busy" in r.err.payload.to_bytes().decode() for r in replies)  # the bucket ran out
    offset, uncertainty = clock_of(session, "sim")
    assert abs(offset - INJECTED) <= uncertainty < 0.01


def test_the_ticks_and_hits_carry_the_daemons_shifted_time(daemon, session) -> None:
    got: list[dict] = []
    sub = session.declare_subscriber("dtxd/sim/control", lambda s: got.append(json.loads(s.payload.to_bytes())))
    try:
        assert wait_for(lambda: len(got) >= 3, 10)
    finally:
        sub.undeclare()
    assert got[-1]["time"] - time.time() == pytest.approx(INJECTED, abs=0.2)


def test_clock_offset_is_for_the_twin_only(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    assert main(["run", "--clock-offset", "0.3", "--config", str(cfg)]) != 0
    assert "--clock-offset shifts the twin's clock: it needs --sim" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--clock-offset"):
        Wall(float("nan"))


def test_the_estimate_keeps_the_exchange_with_the_smallest_round_trip() -> None:
    # (ours sent, theirs, ours back): the second is 2 ms round trip, the others 10 and 40
    exchanges = [(100.0, 99.0, 100.010), (101.0, 100.2, 101.002), (102.0, 101.0, 102.040)]
    offset, uncertainty = clock_offset(exchanges)
    assert offset == pytest.approx(101.001 - 100.2) and uncertainty == pytest.approx(0.001)
    with pytest.raises(ValueError):
        clock_offset([])


def _phase(t: float, period: float) -> float:
    """How far time t is past the nearest multiple of the period, in s (+-period/2)."""
    return (t + period / 2) % period - period / 2


def test_a_wall_clock_moves_its_ticks_onto_the_references_grid_a_tenth_of_a_period_at_a_time() -> None:
    period, skew = 1 / 15, 0.031  # a reference 31 ms ahead of this machine: nearly half a period off its grid
    clock = WallClock(lambda: time.time() + skew)
    t, moves = time.monotonic(), []
    for _ in range(10):
        nxt = clock.align(t + period, period)
        moves.append(nxt - t - period)
        t = nxt
    assert max(abs(m) for m in moves) <= SLEW * period + 1e-6
    assert abs(_phase(t + time.time() - time.monotonic() + skew, period)) < 1e-4  # on the grid within 5 ticks
    assert all(abs(m) < 1e-4 for m in moves[6:])  # ... and stays there
    assert LockstepClock().align(0.37, period) == 0.37


def test_after_a_sync_the_daemons_ticks_fall_on_the_senders_grid(daemon, session) -> None:
    period, skew = 1 / daemon.trained.rate, -0.021  # the sender's clock: off the daemon's grid
    clock = SkewedClock(session, "conductor", skew=skew)
    try:
        reply = _sync("conductor")
    finally:
        clock.close()
    assert daemon.status()["clock"]["reference"] == "conductor"
    time.sleep(1.0)  # the ticks move a tenth of a period at a time; a second is 15 of them
    got: list[float] = []
    sub = session.declare_subscriber("dtxd/sim/control", lambda s: got.append(json.loads(s.payload.to_bytes())["time"]))
    try:
        assert wait_for(lambda: len(got) >= 30, 10)
    finally:
        sub.undeclare()
    off_grid = sorted(abs(_phase(t - reply["offset"], period)) for t in got)  # the tick times on the sender's clock
    assert off_grid[len(off_grid) // 2] < 0.004, off_grid  # a sleep's wake-up late; unlocked, 17 ms on average
