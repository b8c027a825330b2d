"""The bridge and the CLI clients under trouble (issue 10, items 8 and 12), with real Zenoh sessions on loopback.

A real Bridge serves dtxd/sim/... on its own asyncio loop (a thread), with handlers that run the
real command parsers; the other side is a plain zenoh-python client session, as a user's would be.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import io
import json
import logging
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

import dtxd.daemon.bridge as bridge_mod
from dtxd.clients.client import ClientError, watch
from dtxd.config import ZenohConfig
from dtxd.daemon.bridge import Bridge
from dtxd.transport import session_config
from dtxd.wire import dumps, parse_estop, parse_pattern, parse_target
from tests.support.loopback import free_port, wait_for, wait_routed, wait_subscribed

LOCKED = Path(__file__).parent.parent / "systemd" / "zenoh-locked.json5"
TIMEOUT = 3.0


def _strict(payload: bytes) -> dict:
    """json.loads that refuses what RFC 8259 has not: NaN, Infinity, -Infinity."""

    def refuse(name: str):
        raise ValueError(f"not JSON: {name}")

    return json.loads(payload, parse_constant=refuse)


def _on_loop(loop: asyncio.AbstractEventLoop, fn: Callable, *args):
    """Run fn on the bridge's loop, as the daemon does, and return its result."""
    done: concurrent.futures.Future = concurrent.futures.Future()

    def run() -> None:
        try:
            done.set_result(fn(*args))
        except BaseException as exc:  # handed to the caller
            done.set_exception(exc)

    loop.call_soon_threadsafe(run)
    return done.result(10)


@pytest.fixture
def loop():
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="bridge-loop", daemon=True)
    thread.start()
    yield loop
    loop.call_soon_threadsafe(loop.stop)
    thread.join(5)
    loop.close()


def _handlers(done: list) -> dict[str, Callable[[bytes], dict]]:
    """The daemon's command handlers without a robot: the real parsers, their results kept in `done`."""

    def target(payload: bytes) -> dict:
        hits = parse_target(payload)
        done.append(hits)
        return {"scheduled": len(hits)}

    def pattern(payload: bytes) -> dict:
        cmd = parse_pattern(payload)
        done.append(cmd)
        return {"pattern": cmd.pattern}

    def estop(payload: bytes) -> dict:
        cmd = parse_estop(payload)
        done.append(cmd)
        return {"estop": cmd.engage}

    return {"cmd/target": target, "cmd/pattern": pattern, "cmd/estop": estop}


class Served:
    """A Bridge for robot "sim" on a free loopback port, open on its loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handlers: dict | None = None) -> None:
        self.loop = loop
        self.cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
        self.done: list = []
        status = {"robot": "sim", "mode": "run", "peak": float("nan")}
        self.bridge = Bridge(self.cfg, "sim", loop, handlers or _handlers(self.done), lambda: status)
        _on_loop(loop, self.bridge.open)

    def client(self) -> zenoh.Session:
        return zenoh.open(session_config(self.cfg, client=True))

    def close(self) -> None:
        _on_loop(self.loop, self.bridge.close)


@pytest.fixture
def served(loop):
    s = Served(loop)
    yield s
    s.close()


def _state(k: int) -> dict:
    return {"time": time.time(), "tick": k, "mode": "run", "angle": [0.1, -0.2], "o": 0.0, "band_peak": 0.01}


def _control(k: int) -> dict:
    return {
        "time": time.time(),
        "tick": k,
        "target": [0.0] * 8,
        "predicted": [0.5] * 8,
        "measured": 0.0,
        "command": [0.1, -0.1],
        "loss": 0.2,
        "compute_ms": 12.0,
        "slack_ms": 40.0,
        "sensor_to_command_ms": None,
        "overruns": 0,
        "mode": "run",
    }


# -- a: dtxd watch --------------------------------------------------------------------------------------------
def test_watch_prints_only_lines_it_formats_and_ends_when_the_daemon_goes(served) -> None:
    out, ended = io.StringIO(), {}

    def run() -> None:
        try:
            watch(served.cfg, "sim", out=out, seconds=20)
            ended["exc"] = None
        except Exception as exc:
            ended["exc"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert wait_for(lambda: "watching dtxd/sim" in out.getvalue())
    assert wait_subscribed(served.bridge, "control", "event/hit")  # the client's subscriptions reach the bridge
    for k in range(5):
        served.bridge.publish("state", _state(k))
        served.bridge.publish("control", _control(k))
        time.sleep(0.02)  # a daemon's ticks come apart: the feed's pace, not a wait
    served.bridge.publish("event/hit", {"time": time.time(), "volume": 1.25, "band_peak": 0.3, "tick": 4})
    assert wait_for(lambda: out.getvalue().count("\ntick ") == 5 and "HIT volume 1.25" in out.getvalue())

    started = time.monotonic()
    served.close()  # the daemon goes: its liveliness token is withdrawn
    thread.join(10)
    assert not thread.is_alive(), "watch still running after the daemon went"
    assert time.monotonic() - started < 5
    assert isinstance(ended["exc"], ClientError) and "dtxd/sim is gone" in str(ended["exc"])
    lines = out.getvalue().splitlines()
    assert lines[-1] == "daemon dtxd/sim is gone"
    assert all(line.strip() for line in lines), "a blank line in watch's output"
    assert len(lines) == 1 + 5 + 1 + 1  # watching, 5 ticks (no line for state), the hit, gone


def test_watch_of_a_robot_that_is_not_there_says_so(served) -> None:
    out = io.StringIO()
    started = time.monotonic()
    with pytest.raises(ClientError, match="no daemon dtxd/ghost alive"):
        watch(served.cfg, "ghost", out=out, seconds=10)
    assert time.monotonic() - started < 8


# -- b: a second daemon on a bound port --------------------------------------------------------------------
def test_a_bridge_on_a_port_another_session_holds_fails_with_one_line_naming_it(loop) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ZenohConfig(listen=(endpoint,))
    with zenoh.open(session_config(cfg)) as first:
        second = Bridge(cfg, "sim", loop, _handlers([]), dict)
        with pytest.raises(RuntimeError) as err:
            second.open()
        assert type(err.value) is bridge_mod.BridgeError
        # The holder is this very process, which is not named: tests/test_port_holders.py names another's.
        assert str(err.value) == f"{endpoint} is in use by another program (another dtxd? `ss -ltnp` names it)"
        # The first session is untouched: a client still reaches it.
        with zenoh.open(session_config(cfg, client=True)) as c:
            assert str(c.zid()) and str(first.zid())


def test_any_zenoh_error_in_open_is_a_bridge_error(loop) -> None:
    nobody = f"tcp/127.0.0.1:{free_port()}"
    cfg = ZenohConfig(mode="client", listen=(), connect=(nobody,))  # a client fails at once when nobody listens
    with pytest.raises(RuntimeError) as err:
        Bridge(cfg, "sim", loop, _handlers([]), dict).open()
    assert type(err.value) is bridge_mod.BridgeError
    assert nobody in str(err.value) and "\n" not in str(err.value)


# -- c: bad Zenoh config files -----------------------------------------------------------------------------
def _one_line_error(cfg: ZenohConfig) -> str:
    with pytest.raises(ValueError) as err:  # before zenoh opens anything
        session_config(cfg)
    assert isinstance(err.value, bridge_mod.BridgeError)
    message = str(err.value)
    assert "\n" not in message and ".rs:" not in message
    return message


def test_the_locked_config_with_a_missing_user_file_names_it(tmp_path: Path, loop) -> None:
    users = tmp_path / "zenoh-users.txt"  # not written
    conf = tmp_path / "zenoh.json5"
    conf.write_text(LOCKED.read_text().replace("/etc/dtxd/zenoh-users.txt", str(users)))
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), config_file=str(conf))
    message = _one_line_error(cfg)
    assert str(users) in message and "No such file" in message
    with pytest.raises(bridge_mod.BridgeError, match=re.escape(str(users))):
        Bridge(cfg, "sim", loop, _handlers([]), dict).open()
    with pytest.raises(ClientError, match=re.escape(str(users))):  # the CLI clients say the same
        watch(cfg, "sim", out=io.StringIO(), seconds=1)


def test_a_missing_or_malformed_config_file_is_one_line_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "nope.json5"
    assert str(missing) in _one_line_error(ZenohConfig(config_file=str(missing)))
    bad = tmp_path / "bad.json5"
    bad.write_text("{\n  mode: peer,\n}\n")  # an unquoted string
    message = _one_line_error(ZenohConfig(config_file=str(bad)))
    assert str(bad) in message and "line 2" in message
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ colour: 'red' }")
    message = _one_line_error(ZenohConfig(config_file=str(unknown)))
    assert str(unknown) in message and "colour" in message


# -- e: replies under the concrete key ---------------------------------------------------------------------
def test_a_wildcard_get_is_answered_under_the_concrete_key(served) -> None:
    with served.client() as s:
        replies = list(s.get("dtxd/*/status", timeout=TIMEOUT))
        assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == ["dtxd/sim/status"]
        payload = dumps({"pattern": "random", "seed": 2})
        replies = list(s.get("dtxd/*/cmd/pattern", payload=payload, timeout=TIMEOUT))
        assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == ["dtxd/sim/cmd/pattern"]
        replies = list(s.get("dtxd/si$*/cmd/estop", payload=dumps({"estop": True}), timeout=TIMEOUT))
        assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == ["dtxd/sim/cmd/estop"]
    assert [type(d).__name__ for d in served.done] == ["PatternCommand", "EstopCommand"]


# -- f: deep nesting, and the generic error path -------------------------------------------------------------
DEEP = b'{"v": 1, "hits": ' + b"[" * 2000 + b"]" * 2000 + b"}"


def test_a_deeply_nested_command_is_refused_by_name(served) -> None:
    errors: list[dict] = []
    with served.client() as s:
        s.declare_subscriber("dtxd/sim/error", lambda smp: errors.append(_strict(smp.payload.to_bytes())))
        assert wait_subscribed(served.bridge, "error") and wait_routed(s, "dtxd/sim/cmd/target")
        (reply,) = list(s.get("dtxd/sim/cmd/target", payload=DEEP, timeout=TIMEOUT))
        assert reply.err is not None
        assert "nests too deeply" in _strict(reply.err.payload.to_bytes())["error"]
        s.put("dtxd/sim/cmd/target", DEEP)
        assert wait_for(lambda: len(errors) == 1, 5)
    assert "nests too deeply" in errors[0]["error"] and errors[0]["key"] == "dtxd/sim/cmd/target"
    assert served.bridge.rejected == 2 and served.done == []


def _lines(caplog, level: int = logging.WARNING) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "dtxd.daemon.bridge" and r.levelno >= level]


def _accounted(records: list[logging.LogRecord], first: str, more: str) -> int:
    """Occurrences the log accounts for: one per `first` line, n per "<more> n" summary line."""
    n = 0
    for r in records:
        text = r.getMessage()
        if first in text:
            n += 1
        elif m := re.search(more, text):
            n += int(m[1].replace(",", ""))
    return n


def test_a_handler_that_fails_on_every_command_logs_one_traceback(loop, caplog) -> None:
    def broken(payload: bytes) -> dict:
        raise ZeroDivisionError("a bug in a handler")

    served = Served(loop, {"cmd/target": broken, "cmd/pattern": broken, "cmd/estop": broken})
    caplog.set_level(logging.INFO, logger="dtxd.daemon.bridge")
    n = 300
    try:
        with served.client() as s:
            assert wait_routed(s, "dtxd/sim/cmd/target")
            for _ in range(n):
                s.put("dtxd/sim/cmd/target", b"{}", congestion_control=zenoh.CongestionControl.BLOCK)
            (reply,) = list(s.get("dtxd/sim/cmd/target", payload=b"{}", timeout=TIMEOUT))
            assert "internal error" in _strict(reply.err.payload.to_bytes())["error"]
            assert wait_for(lambda: served.bridge.rejected == n + 1)
    finally:
        served.close()  # says what it held back
    records = _lines(caplog)
    assert sum(r.exc_info is not None for r in records) == 1  # one traceback, not 301
    assert len(records) <= 6
    assert _accounted(records, "command on dtxd/sim/cmd/target failed", r"([\d,]+) more commands on") == n + 1


# -- g: a flood of bad puts -----------------------------------------------------------------------------------
def test_a_flood_of_bad_puts_is_counted_and_published_but_logged_once_a_second(served, caplog) -> None:
    caplog.set_level(logging.INFO, logger="dtxd.daemon.bridge")
    n, errors = 5000, []
    with served.client() as s:
        s.declare_subscriber("dtxd/sim/error", lambda smp: errors.append(smp.payload.to_bytes()))
        assert wait_subscribed(served.bridge, "error") and wait_routed(s, "dtxd/sim/cmd/target")
        started = time.monotonic()
        for _ in range(n):
            s.put(
                "dtxd/sim/cmd/target",
                b'{"v": 1, "volume": 9, "in": 1}',
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        # Bounded (issue 23): what the bridge's queue cannot hold is dropped unread, and counted.
        assert wait_for(lambda: served.bridge.rejected + served.bridge.dropped == n, 30)
        assert wait_for(lambda: served.bridge.waiting == 0, 10)
        took = time.monotonic() - started
        rejected, dropped = served.bridge.rejected, served.bridge.dropped
        assert rejected > 0 and dropped > 0
        # Every refusal is published on error (and once a second, a message of what was dropped).
        assert wait_for(lambda: len(errors) >= rejected, 10), f"{len(errors)} of {rejected} rejections published"
        # The last summaries come a second after the flood at most.
        summed = lambda first, more: _accounted(_lines(caplog), first, more)  # noqa: E731
        assert wait_for(lambda: summed("dropped a bad put", r"dropped ([\d,]+) more") == rejected, 3)
        assert wait_for(lambda: summed("\0", r"dropped ([\d,]+) commands on") == dropped, 3)
    records = _lines(caplog)
    assert len(records) <= 2 * (2 + took / bridge_mod.LOG_EVERY), [r.getMessage() for r in records]
    assert served.bridge.accepted == 0 and served.done == []


# -- h, item 8: the schema field and strict JSON -----------------------------------------------------------
def test_dumps_refuses_a_field_under_v_and_sends_non_finite_floats_as_null() -> None:
    with pytest.raises(ValueError, match='"v"'):
        dumps({"tick": 3, "v": 0.02})
    doc = _strict(dumps({"a": float("nan"), "b": [1.0, float("inf"), {"c": -float("inf")}], "d": (0.5, float("nan"))}))
    assert doc == {"v": 1, "a": None, "b": [1.0, None, {"c": None}], "d": [0.5, None]}
    assert next(iter(doc)) == "v"


def test_every_payload_on_every_key_is_strict_json_with_schema_1(served) -> None:
    got: dict[str, list[bytes]] = {}
    nan = float("nan")
    with served.client() as s:
        s.declare_subscriber(
            "dtxd/sim/**", lambda smp: got.setdefault(str(smp.key_expr), []).append(smp.payload.to_bytes())
        )
        assert wait_subscribed(served.bridge, "state", "control", "event/hit", "error")
        for k in range(3):
            served.bridge.publish("state", {**_state(k), "o": nan, "band_peak": float("inf")})
            served.bridge.publish("control", {**_control(k), "predicted": [nan] * 8, "loss": nan})
        served.bridge.publish("event/hit", {"time": time.time(), "volume": 1.0, "band_peak": nan, "tick": 2})
        served.bridge.publish("error", {"source": "mic", "error": "stalled", "time": time.time()})
        s.put("dtxd/sim/cmd/target", dumps({"volume": 9, "in": 1}))  # refused: published on error
        replies = [*s.get("dtxd/sim/status", timeout=TIMEOUT)]
        replies += [*s.get("dtxd/sim/cmd/target", payload=dumps({"volume": 1, "in": 1}), timeout=TIMEOUT)]
        replies += [*s.get("dtxd/sim/cmd/target", payload=dumps({"volume": nan, "in": 1}), timeout=TIMEOUT)]
        assert wait_for(lambda: sum(map(len, got.values())) >= 3 + 3 + 1 + 2)
    keys = {"dtxd/sim/state", "dtxd/sim/control", "dtxd/sim/event/hit", "dtxd/sim/error"}
    assert set(got) >= keys
    for key, payloads in got.items():
        for payload in payloads:
            assert _strict(payload)["v"] == 1, (key, payload)
    assert _strict(got["dtxd/sim/state"][0])["o"] is None
    assert _strict(got["dtxd/sim/control"][0])["predicted"] == [None] * 8
    assert len(replies) == 3
    docs = [_strict((r.ok or r.err).payload.to_bytes()) for r in replies]
    assert all(d["v"] == 1 for d in docs)
    assert docs[0]["ok"] and docs[0]["peak"] is None and docs[1] == {"v": 1, "ok": True, "scheduled": 1}
    assert not docs[2]["ok"] and "finite" in docs[2]["error"]  # NaN sent as null: "must be a finite number"
