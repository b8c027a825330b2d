"""What the daemon keeps on disk, when the disk says no (issue 23, items 1 and 10).

The e-stop latch: its reply says what is true, a clear that cannot be stored is refused, and a
latch that cannot be read holds the arm. The recording: when it stops, Zenoh and the status say
so, and control goes on. The tests run as root, so a chmod would not stop a write: a regular
file where a directory should be does.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import zenoh

from dtxd.clients.client import ClientError, request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.safety import EstopLatch
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.transport import session_config
from tests.support.loopback import free_port, wait_for, wait_routed, wait_subscribed


def _block(folder: Path) -> None:
    """Replace a directory by a regular file of the same name: nothing can be written under it."""
    shutil.rmtree(folder)
    folder.write_text("a file where a directory was\n")


def test_a_clear_that_cannot_be_stored_leaves_the_latch_engaged(tmp_path: Path) -> None:
    folder = tmp_path / "state"
    latch = EstopLatch(folder / "estop-sim.json")
    latch.set(True)
    _block(folder)
    with pytest.raises(OSError):
        latch.set(False)
    assert latch.engaged and str(folder) in latch.error  # "File exists": mkdir meets the file
    with pytest.raises(OSError):  # an engage that cannot be stored engages all the same
        latch.set(True)
    assert latch.engaged
    fresh = EstopLatch(folder / "estop-sim.json")  # a restart: the latch cannot be looked at
    assert fresh.engaged and "unreadable" in fresh.error


def test_a_latch_that_never_existed_is_clear_and_a_malformed_one_engaged(tmp_path: Path) -> None:
    assert not EstopLatch(tmp_path / "new" / "estop-sim.json").engaged  # a first start: no directory yet
    path = tmp_path / "estop-sim.json"
    path.write_text('{"estop": "no"}')
    assert EstopLatch(path).engaged


@pytest.fixture
def blocked_daemon(tmp_path: Path):
    """A daemon whose latch is a folder: it can be neither read nor written.

    (A state_dir under a regular file is refused at start now, as [daemon] record is: issue 33;
    tests/test_state_dir.py.)
    """
    (tmp_path / "state" / "estop-sim.json").mkdir(parents=True)
    zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    daemon_cfg = DaemonConfig(pattern="constant", state_dir=str(tmp_path / "state"))
    cfg = dataclasses.replace(Config(), daemon=daemon_cfg, zenoh=zcfg)
    with running_in_thread(Daemon(cfg, sim=True, seed=4)) as d:
        yield d


def test_a_daemon_that_cannot_keep_its_estop_says_so_and_never_releases_the_arm(blocked_daemon) -> None:
    d, zcfg = blocked_daemon, blocked_daemon.cfg.zenoh
    assert d.mode == "estop"  # a start with an unreadable latch holds the arm
    st = request(zcfg, "sim", "status", None)
    assert st["estop"] is True and st["estop_latch"]["ok"] is False
    errors: list[dict] = []
    with zenoh.open(session_config(zcfg, client=True)) as s:
        s.declare_subscriber("dtxd/sim/error", lambda m: errors.append(json.loads(m.payload.to_bytes())))
        assert wait_subscribed(d.bridge, "error")  # else an error published before it is lost
        reply = request(zcfg, "sim", "cmd/estop", {"estop": True})
        assert reply["ok"] and reply["estop"] is True and reply["persisted"] is False
        assert "Is a directory" in reply["error"]
        assert wait_for(lambda: any(e.get("source") == "estop" and "memory only" in e["error"] for e in errors), 5)
        with pytest.raises(ClientError, match="cannot clear the e-stop, it stays engaged"):
            request(zcfg, "sim", "cmd/estop", {"estop": False})
        assert wait_routed(s, "dtxd/sim/cmd/estop")
        s.put("dtxd/sim/cmd/estop", b'{"v": 1, "estop": false}')  # a put is refused the same way
        assert wait_for(lambda: any("cannot clear" in e["error"] for e in errors), 5)
    ticks = d.counters["ticks"]
    assert wait_for(lambda: d.counters["ticks"] >= ticks + 5, 5)
    assert d.mode == "estop" and d.safety.estopped and d.last.command == [0.0, 0.0]


def test_a_recording_that_stops_is_published_and_control_goes_on(tmp_path: Path) -> None:
    zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    daemon_cfg = DaemonConfig(pattern="constant", record=str(tmp_path / "runs"), state_dir=str(tmp_path / "state"))
    cfg = dataclasses.replace(Config(), daemon=daemon_cfg, zenoh=zcfg)
    errors: list[dict] = []
    with running_in_thread(Daemon(cfg, sim=True, seed=5)) as d, zenoh.open(session_config(zcfg, client=True)) as s:
        s.declare_subscriber("dtxd/sim/error", lambda m: errors.append(json.loads(m.payload.to_bytes())))
        assert wait_subscribed(d.bridge, "error")
        assert wait_for(lambda: d.recorder.writer.n_steps >= 15, 10)  # a batch is on disk: recording works
        (run,) = (tmp_path / "runs").glob("*.zarr")
        _block(run / "angle")  # as a full disk would, the next batch cannot be written
        assert wait_for(lambda: any(e.get("source") == "recorder" for e in errors), 10), errors
        st = request(zcfg, "sim", "status", None)
        assert st["recording"]["ok"] is False and "writing failed" in st["recording"]["error"]
        ticks = d.counters["ticks"]
        assert wait_for(lambda: d.counters["ticks"] >= ticks + 15, 5)  # a second more of control
        assert d.mode == "run" and d.counters["listener_errors"] == 0
