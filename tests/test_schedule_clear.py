"""A full schedule can be cleared (issue 23, item 7): `cmd/clear`, `dtxd target --clear`, and the e-stop.

One daemon on the twin with the shipped default model and the pattern off, so that every hit
is one a client asked for.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import pytest
import zenoh

from dtxd.cli import main
from dtxd.clients.client import ClientError, request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.timeline import MAX_PENDING
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.transport import session_config
from tests.support.loopback import free_port, wait_for, wait_routed

PORT = free_port()
ZCFG = ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",))


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    cfg = dataclasses.replace(Config(), daemon=DaemonConfig(pattern="off", state_dir=str(state)), zenoh=ZCFG)
    with running_in_thread(Daemon(cfg, sim=True, seed=3)) as d:
        yield d


def _fill(sender: str, n: int, ahead: float = 1000.0) -> None:
    """n hits from `sender`, `ahead` s and more from now, in batches of 64 put as fast as they go."""
    with zenoh.open(session_config(ZCFG, client=True)) as s:
        assert wait_routed(s, "dtxd/sim/cmd/target")  # a put before the route is known is lost
        for first in range(0, n, 64):
            hits = [{"volume": 1.0, "in": ahead + 0.01 * i} for i in range(first, min(n, first + 64))]
            payload = json.dumps({"v": 1, "sender": sender, "hits": hits})
            s.put("dtxd/sim/cmd/target", payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _pending(d: Daemon) -> int:
    return d.status()["pending_targets"]


def test_a_full_schedule_is_cleared_and_the_next_target_is_struck(daemon, tmp_path: Path, capsys) -> None:
    _fill("filler", MAX_PENDING)
    assert wait_for(lambda: _pending(daemon) == MAX_PENDING, 20), _pending(daemon)
    with pytest.raises(ClientError, match="the schedule is full"):
        request(ZCFG, "sim", "cmd/target", {"volume": 1.0, "in": 1.0})

    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n')
    assert main(["--config", str(cfg), "target", "--clear"]) == 0
    assert json.loads(capsys.readouterr().out)["cleared"] == MAX_PENDING
    assert _pending(daemon) == 0

    hits = daemon.counters["hits"]
    asked = time.monotonic()
    assert request(ZCFG, "sim", "cmd/target", {"volume": 1.0, "in": 1.0})["scheduled"] == 1
    # Struck: with the pattern off, the only hit asked for; within half a second of its time.
    assert wait_for(lambda: daemon.counters["hits"] > hits, 5), "the target after the clear was not struck"
    assert 0.5 < time.monotonic() - asked < 1.5 + 0.1  # polled every 20 ms
    assert daemon.mode == "run"


def test_a_clear_with_a_sender_removes_only_its_hits(daemon) -> None:
    _fill("alice", 100)
    _fill("bob", 30)
    assert wait_for(lambda: _pending(daemon) == 130, 10), _pending(daemon)
    reply = request(ZCFG, "sim", "cmd/clear", {"sender": "alice"})
    assert reply["cleared"] == 100 and reply["pending"] == 30
    with zenoh.open(session_config(ZCFG, client=True)) as s:
        assert wait_routed(s, "dtxd/sim/cmd/clear")
        s.put("dtxd/sim/cmd/clear", b'{"v": 1, "sender": "bob"}')  # a put clears as a get does
    assert wait_for(lambda: _pending(daemon) == 0, 5)
    with pytest.raises(ClientError, match='"sender"'):
        request(ZCFG, "sim", "cmd/clear", {"sender": "no spaces"})


def test_the_estop_clears_the_schedule(daemon) -> None:
    _fill("carol", 64)
    assert wait_for(lambda: _pending(daemon) == 64, 10)
    try:
        reply = request(ZCFG, "sim", "cmd/estop", {"estop": True})
        assert reply["estop"] is True and reply["cleared"] == 64 and reply["persisted"] is True
        assert _pending(daemon) == 0
    finally:
        request(ZCFG, "sim", "cmd/estop", {"estop": False})
    assert wait_for(lambda: daemon.mode == "run", 5)


def test_dtxd_target_needs_a_volume_unless_it_clears(daemon, tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n')
    assert main(["--config", str(cfg), "target", "--in", "1"]) == 78
    assert "give --volume" in capsys.readouterr().err
    assert main(["--config", str(cfg), "target", "--clear", "--volume", "1"]) == 78
    assert main(["--config", str(cfg), "target", "--volume", "1", "--in", "50", "--sender", "dave"]) == 0
    capsys.readouterr()
    assert main(["--config", str(cfg), "target", "--clear", "--sender", "dave"]) == 0
    assert json.loads(capsys.readouterr().out)["cleared"] == 1
