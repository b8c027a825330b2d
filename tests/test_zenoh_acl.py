"""The locked-down Zenoh config of docs/zenoh.md (systemd/zenoh-locked.json5) does what it says, on loopback.

The daemon's side is a real Bridge opened with the shipped file (only the user file's path
swapped for the test's); the others are client sessions with their own user and password.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import io
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from dtxd.clients.client import watch
from dtxd.config import ZenohConfig
from dtxd.daemon.bridge import Bridge
from dtxd.transport import session_config
from dtxd.wire import dumps, parse_clock, parse_pattern, parse_target
from tests.support.loopback import answered, free_port, wait_for, wait_subscribed

LOCKED = Path(__file__).parent.parent / "systemd" / "zenoh-locked.json5"
USERS = {"operator": "op-secret", "viewer": "view-secret", "dtxd": "daemon-secret"}
TELEMETRY = ("state", "control", "event/hit", "error")


def _on_loop(loop: asyncio.AbstractEventLoop, fn: Callable) -> None:
    done: concurrent.futures.Future = concurrent.futures.Future()

    def run() -> None:
        try:
            done.set_result(fn())
        except BaseException as exc:  # handed to the caller
            done.set_exception(exc)

    loop.call_soon_threadsafe(run)
    done.result(10)


def _tick(bridge: Bridge, stop: threading.Event) -> None:
    """state and control at 20 Hz, as the daemon's control loop publishes them."""
    k = 0
    while not stop.wait(0.05):
        bridge.publish("state", {"tick": k, "mode": "run", "angle": [0.0, 0.0], "o": 0.0, "band_peak": 0.0})
        control = {"target": [0.0] * 8, "predicted": None, "measured": 0.0, "command": [0.0, 0.0]}
        bridge.publish(
            "control", {"tick": k, "mode": "run", **control, "compute_ms": 1.0, "slack_ms": 40.0, "overruns": 0}
        )
        k += 1


@pytest.fixture
def daemon_side(tmp_path: Path):
    """A Bridge for robot "sim" with the shipped config, as the daemon opens it, publishing state."""
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    conf = tmp_path / "zenoh.json5"
    conf.write_text(LOCKED.read_text().replace("/etc/dtxd/zenoh-users.txt", str(users)))
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), config_file=str(conf))
    received: list[object] = []

    def target(payload: bytes) -> dict:
        received.extend(parse_target(payload))
        return {"scheduled": len(received)}

    def pattern(payload: bytes) -> dict:
        received.append(cmd := parse_pattern(payload))
        return {"pattern": cmd.pattern}

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="bridge-loop", daemon=True)
    thread.start()
    bridge = Bridge(cfg, "sim", loop, {"cmd/target": target, "cmd/pattern": pattern}, lambda: {"robot": "sim"})
    _on_loop(loop, bridge.open)
    stop = threading.Event()
    ticker = threading.Thread(target=_tick, args=(bridge, stop))
    ticker.start()
    try:
        yield cfg, received, bridge
    finally:
        stop.set()
        ticker.join()
        _on_loop(loop, bridge.close)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


def _client(cfg: ZenohConfig, user: str, password: str) -> zenoh.Session:
    conf = session_config(ZenohConfig(listen=cfg.listen), client=True)
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


def _put_and_watch(session: zenoh.Session, payload: bytes) -> int:
    """Put a command, and count the telemetry messages seen meanwhile (more than 5 ends the wait).

    The put has been handled (or dropped by the ACL) once the status get after it is answered.
    """
    seen = []
    sub = session.declare_subscriber("dtxd/sim/state", lambda sample: seen.append(1))
    session.put("dtxd/sim/cmd/target", payload)
    assert answered(session, "dtxd/sim/status")
    wait_for(lambda: len(seen) > 5)
    sub.undeclare()
    return len(seen)


def test_only_the_operator_puts_commands_and_everyone_reads_telemetry(daemon_side) -> None:
    cfg, received, bridge = daemon_side
    with _client(cfg, "viewer", USERS["viewer"]) as viewer:
        assert _put_and_watch(viewer, b'{"v": 1, "volume": 1, "in": 1}') > 5  # telemetry flows to a viewer
    assert received == [] and bridge.rejected == 0  # its put was dropped by the ACL
    with _client(cfg, "operator", USERS["operator"]) as operator:
        assert _put_and_watch(operator, b'{"v": 1, "volume": 2, "in": 1}') > 5
        assert wait_for(lambda: len(received) == 1, 5.0)
        assert received[0].volume == 2.0
        # ... and gets commands, with the daemon's reply.
        (reply,) = list(operator.get("dtxd/sim/cmd/pattern", payload=dumps({"pattern": "off"}), timeout=3.0))
        assert json.loads(reply.ok.payload.to_bytes()) == {"v": 1, "ok": True, "pattern": "off"}
        # Everyone may read the status.
        (reply,) = list(operator.get("dtxd/sim/status", timeout=3.0))
        assert json.loads(reply.ok.payload.to_bytes())["robot"] == "sim"


def _impostor(session: zenoh.Session) -> list[object]:
    """Everything a client may try, to pose as a daemon: fake telemetry, a token, a status queryable."""
    for name in TELEMETRY:
        session.put(f"dtxd/sim/{name}", b'{"v": 1, "fake": true}')
    token = session.liveliness().declare_token("dtxd/fake/alive")
    status = session.declare_queryable(
        "dtxd/fake/status", lambda q: q.reply("dtxd/fake/status", b'{"v": 1, "fake": true}')
    )
    assert answered(session, "dtxd/sim/status")  # the token and the queryable are through the router (or refused)
    for name in TELEMETRY:
        session.put(f"dtxd/sim/{name}", b'{"v": 1, "fake": true}')
    assert answered(session, "dtxd/sim/status")  # ... and these puts forwarded to the other client (or dropped)
    return [token, status]


def _seen_by_another_client(
    cfg: ZenohConfig, bridge: Bridge, act: Callable[[], object]
) -> tuple[list[bytes], list[str], list[str]]:
    """What a second viewer sees while `act` runs: the fake payloads, the daemons alive, the status replies.

    `act` returns once what it sent is through the router (`answered`): the viewer's gets come after.
    """
    fakes: list[bytes] = []
    with _client(cfg, "viewer", USERS["viewer"]) as watcher:

        def keep(sample: zenoh.Sample) -> None:
            if b"fake" in sample.payload.to_bytes():
                fakes.append(sample.payload.to_bytes())

        for name in TELEMETRY:  # key by key: the ACL lets no one subscribe to more (dtxd/** is denied)
            watcher.declare_subscriber(f"dtxd/sim/{name}", keep)
        assert wait_subscribed(bridge, *TELEMETRY)  # the router (the daemon's session) knows them
        held = act()
        alive = sorted(str(r.ok.key_expr) for r in watcher.liveliness().get("dtxd/*/alive", timeout=2.0) if r.ok)
        status = sorted(str(r.ok.key_expr) for r in watcher.get("dtxd/*/status", timeout=2.0) if r.ok)
        del held
    return fakes, alive, status


def test_a_viewer_cannot_publish_telemetry_nor_pose_as_a_daemon(daemon_side) -> None:
    cfg, received, bridge = daemon_side
    with _client(cfg, "viewer", USERS["viewer"]) as viewer:
        fakes, alive, status = _seen_by_another_client(cfg, bridge, lambda: _impostor(viewer))
    assert fakes == []  # every put dropped by the ACL
    assert alive == ["dtxd/sim/alive"]  # its token was not declared
    assert status == ["dtxd/sim/status"]  # nor its queryable
    assert received == [] and bridge.rejected == 0


def test_the_daemons_user_may_publish_telemetry_and_declare_liveliness(daemon_side) -> None:
    """The rule that denies viewers is not a deny-all: user dtxd (a daemon joining this one) may."""
    cfg, _, bridge = daemon_side
    with _client(cfg, "dtxd", USERS["dtxd"]) as daemon:
        fakes, alive, status = _seen_by_another_client(cfg, bridge, lambda: _impostor(daemon))
    assert len(fakes) >= len(TELEMETRY)
    assert alive == ["dtxd/fake/alive", "dtxd/sim/alive"]
    assert status == ["dtxd/fake/status", "dtxd/sim/status"]


def test_dtxd_watch_works_for_a_viewer(daemon_side, tmp_path: Path) -> None:
    """The CLI's watch asks for no more than a viewer may: it finds the daemon and shows its ticks."""
    cfg, _, _ = daemon_side
    viewer = tmp_path / "viewer.json5"
    viewer.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "viewer", "password": USERS["viewer"]}}}}))
    out = io.StringIO()
    watch(ZenohConfig(listen=cfg.listen, config_file=str(viewer)), None, out=out, seconds=1.5)
    assert out.getvalue().startswith("watching dtxd/sim")
    assert out.getvalue().count("\ntick ") >= 5


def test_a_client_with_a_wrong_password_cannot_connect(daemon_side) -> None:
    cfg, _, _ = daemon_side
    with pytest.raises(zenoh.ZError):
        _client(cfg, "operator", "guess")


def test_the_docs_show_the_shipped_file() -> None:
    body = "\n".join(line for line in LOCKED.read_text().splitlines() if not line.startswith("//"))
    assert body in (LOCKED.parent.parent / "docs" / "zenoh.md").read_text()


def _answer_clock(session: zenoh.Session, sender: str):
    """The sender's side of `cmd/sync`: dtxd/clock/<sender> answers its wall time."""
    key = f"dtxd/clock/{sender}"
    return session.declare_queryable(key, lambda q: q.reply(key, dumps({"time": time.time()})))


def _daemon_asks(bridge: Bridge, key: str) -> tuple[float, bytes, float] | None:
    """The daemon's query of a sender's clock, as `cmd/sync` makes it, on the bridge's loop."""
    return asyncio.run_coroutine_threadsafe(bridge.ask(key, dumps({}).encode(), 1.0), bridge._loop).result(10)


def test_the_operators_clock_answers_the_daemon_and_everyone_may_ask_the_daemons(daemon_side) -> None:
    cfg, _, bridge = daemon_side
    with _client(cfg, "operator", USERS["operator"]) as operator, _client(cfg, "viewer", USERS["viewer"]) as viewer:
        op, fake = _answer_clock(operator, "op"), _answer_clock(viewer, "fake")
        assert answered(operator, "dtxd/sim/status") and answered(viewer, "dtxd/sim/status")  # both declared
        assert wait_for(lambda: _daemon_asks(bridge, "dtxd/clock/op") is not None, 5.0)
        assert abs(parse_clock(_daemon_asks(bridge, "dtxd/clock/op")[1]) - time.time()) < 1.0
        assert _daemon_asks(bridge, "dtxd/clock/fake") is None  # a viewer cannot pose as a sender
        for client in (operator, viewer):
            (reply,) = list(client.get("dtxd/sim/clock", timeout=3.0))
            assert abs(parse_clock(reply.ok.payload.to_bytes()) - time.time()) < 1.0
        op.undeclare()
        fake.undeclare()
