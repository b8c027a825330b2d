"""The README's locked-down Zenoh config (systemd/zenoh-locked.json5) does what it says, on loopback."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from dtxd.bridge import ZenohConfig, session_config

LOCKED = Path(__file__).parent.parent / "systemd" / "zenoh-locked.json5"
PORT = 7463
USERS = {"operator": "op-secret", "viewer": "view-secret"}


@pytest.fixture
def daemon_side(tmp_path: Path):
    """A session with the shipped config, as the daemon opens it, serving cmd/target and telemetry."""
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    conf = tmp_path / "zenoh.json5"
    conf.write_text(LOCKED.read_text().replace("/etc/dtxd/zenoh-users.txt", str(users)))
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",), config_file=str(conf))
    received: list[bytes] = []
    with zenoh.open(session_config(cfg)) as s:
        s.declare_subscriber("dtxd/sim/cmd/target", lambda sample: received.append(sample.payload.to_bytes()))
        pub = s.declare_publisher("dtxd/sim/state")
        stop = threading.Event()
        ticker = threading.Thread(target=lambda: [pub.put(b"{}") for _ in iter(lambda: stop.wait(0.05), True)])
        ticker.start()
        try:
            yield cfg, received
        finally:
            stop.set()
            ticker.join()


def _client(cfg: ZenohConfig, user: str, password: str) -> zenoh.Session:
    conf = session_config(ZenohConfig(listen=cfg.listen), client=True)
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


def _put_and_watch(session: zenoh.Session, payload: bytes) -> int:
    """Put a command, and count the telemetry messages seen in the meantime."""
    seen = []
    sub = session.declare_subscriber("dtxd/sim/state", lambda sample: seen.append(1))
    time.sleep(0.5)
    session.put("dtxd/sim/cmd/target", payload)
    time.sleep(0.5)
    sub.undeclare()
    return len(seen)


def test_only_the_operator_puts_commands_and_everyone_reads_telemetry(daemon_side) -> None:
    cfg, received = daemon_side
    with _client(cfg, "viewer", USERS["viewer"]) as viewer:
        assert _put_and_watch(viewer, b'{"volume": 1, "in": 1}') > 5  # telemetry flows to a viewer
    assert received == []  # its put was dropped by the ACL
    with _client(cfg, "operator", USERS["operator"]) as operator:
        assert _put_and_watch(operator, b'{"volume": 2, "in": 1}') > 5
    assert received == [b'{"volume": 2, "in": 1}']


def test_a_client_with_a_wrong_password_cannot_connect(daemon_side) -> None:
    cfg, _ = daemon_side
    with pytest.raises(zenoh.ZError):
        _client(cfg, "operator", "guess")


def test_the_readme_shows_the_shipped_file() -> None:
    body = "\n".join(line for line in LOCKED.read_text().splitlines() if not line.startswith("//"))
    assert body in (LOCKED.parent.parent / "README.md").read_text()
