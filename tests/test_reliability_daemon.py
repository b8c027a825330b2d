"""The daemon against what users and operators do to it: systemd's own command line, a crash with
the e-stop engaged, a full schedule, a failing servo bus, and strict telemetry."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from dtxd import install
from dtxd.clients.client import request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.timeline import MAX_PENDING
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.transport import session_config
from tests.support.daemon import wait_ticks
from tests.support.loopback import free_port, wait_for, wait_subscribed
from tests.support.notify import Notifications

PORT = free_port()  # one style of port picking: the OS's free loopback port
PORT_1 = free_port()


def _exec_start(config: Path) -> list[str]:
    """The ExecStart of the unit `dtxd service install --config CONFIG` writes for this venv, plus --sim."""
    unit = install.unit(install.Service(config=str(config)))
    line = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
    argv = shlex.split(line.removeprefix("ExecStart="))
    assert argv[0] == str(Path(sys.executable).with_name("dtxd")) and str(config) in argv
    return [*argv, "--sim"]


def _start(argv: list[str], notes: Notifications, log: Path, state: Path) -> subprocess.Popen:
    env = {**os.environ, "NOTIFY_SOCKET": notes.path, "STATE_DIRECTORY": str(state)}
    with log.open("a") as err:
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=err)
    assert notes.wait_for("READY=1", 90), log.read_text()[-3000:]
    return proc


@pytest.mark.slow
def test_the_units_command_line_starts_and_an_estop_survives_a_crash(small_model: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[daemon]\nmodel = "{small_model}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n')
    zcfg, state, log = ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",)), tmp_path / "state", tmp_path / "daemon.log"
    notes = Notifications()
    proc = _start(_exec_start(cfg), notes, log, state)  # systemd sets STATE_DIRECTORY for StateDirectory=dtxd
    try:
        assert request(zcfg, "sim", "cmd/estop", {"estop": True})["estop"] is True
        proc.send_signal(signal.SIGKILL)  # a crash; Restart=on-failure starts it again
        proc.wait(timeout=10)
        notes.got.clear()
        proc = _start(_exec_start(cfg), notes, log, state)
        wait_for(lambda: request(zcfg, "sim", "status", None)["mode"] == "estop")  # from its first tick on
        st = request(zcfg, "sim", "status", None)
        assert st["estop"] is True and st["mode"] == "estop"
        assert request(zcfg, "sim", "cmd/estop", {"estop": False})["estop"] is False
        wait_for(lambda: request(zcfg, "sim", "status", None)["mode"] == "run")
        assert request(zcfg, "sim", "status", None)["mode"] == "run"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        notes.close()
    assert "e-stop engaged (kept in" in log.read_text()


@pytest.fixture(scope="module")
def daemon(small_model, tmp_path_factory):
    cfg = dataclasses.replace(
        Config(),
        daemon=DaemonConfig(
            model=str(small_model), pattern="constant", state_dir=str(tmp_path_factory.mktemp("state"))
        ),
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT_1}",)),
    )
    with running_in_thread(Daemon(cfg, sim=True, seed=2)) as d:
        yield d


def _hits(first: float, n: int) -> bytes:
    return json.dumps({"v": 1, "hits": [{"volume": 1.0, "in": first + 0.1 * i} for i in range(n)]}).encode()


def _collect(zcfg: ZenohConfig, key: str, until: Callable[[list[dict]], bool], seconds: float = 15.0) -> list[dict]:
    """The documents on `key` until `until` holds of them, or `seconds` pass."""
    got: list[dict] = []
    with zenoh.open(session_config(zcfg, client=True)) as s:
        sub = s.declare_subscriber(key, lambda smp: got.append(json.loads(smp.payload.to_bytes())))
        wait_for(lambda: until(got), seconds)
        sub.undeclare()
    return got


def test_a_full_schedule_refuses_whole_batches_and_the_control_task_goes_on(daemon) -> None:
    zcfg = daemon.cfg.zenoh
    with zenoh.open(session_config(zcfg, client=True)) as s:
        for batch in range(MAX_PENDING // 64):  # BLOCK: under load Zenoh may drop a burst of puts
            s.put("dtxd/sim/cmd/target", _hits(100.0 + 7 * batch, 64), congestion_control=zenoh.CongestionControl.BLOCK)
        full = (MAX_PENDING // 64) * 64
        assert wait_for(lambda: daemon.status()["pending_targets"] >= full, 20), daemon.status()["pending_targets"]
        pending = daemon.status()["pending_targets"]
        replies = list(s.get("dtxd/sim/cmd/target", payload=_hits(50.0, 64), timeout=3.0))
    assert len(replies) == 1 and replies[0].err is not None
    assert "the schedule is full" in json.loads(replies[0].err.payload.to_bytes())["error"]
    assert daemon.status()["pending_targets"] <= pending + 1  # nothing of the batch; at most a pattern hit
    # Until the Constant pattern's next hit (one every 2 s) is in the horizon.
    control = _collect(zcfg, "dtxd/sim/control", lambda got: any(max(m["target"]) == 1.0 for m in got))
    assert any(max(m["target"]) == 1.0 for m in control)  # the Constant pattern still schedules its hits
    assert daemon.mode == "run"


CAMERA = {"dtxd/sim/view/camera"}


def _keys(got: list[tuple[str, bytes, bytes | None]]) -> set[str]:
    return {k for k, _, _ in got}


def test_every_telemetry_payload_is_strict_json_with_the_schema_version(daemon) -> None:
    def no_constants(name: str) -> None:
        raise ValueError(f"non-finite number {name} in a payload")

    got: list[tuple[str, bytes, bytes | None]] = []
    with zenoh.open(session_config(daemon.cfg.zenoh, client=True)) as s:
        sub = s.declare_subscriber(
            "dtxd/sim/**",
            lambda m: got.append((str(m.key_expr), m.payload.to_bytes(), m.attachment and m.attachment.to_bytes())),
        )
        # Two Constant hits at least (one every 2 s), and the camera's frames beside them.
        wait_for(lambda: sum(k == "dtxd/sim/event/hit" for k, _, _ in got) >= 2 and _keys(got) >= CAMERA, 10.0)
        sub.undeclare()
    camera = [(p, a) for k, p, a in got if k == "dtxd/sim/view/camera"]
    assert camera and all(p[:2] == b"\xff\xd8" for p, _ in camera)  # a JPEG by design, its metadata beside it
    payloads = [p for k, p, _ in got if k != "dtxd/sim/view/camera"] + [a for _, a in camera]
    docs = [json.loads(p, parse_constant=no_constants) for p in payloads]
    assert docs and all(d["v"] == 1 for d in docs)
    states = [d for d in docs if "angle" in d]
    hits = [d for d in docs if "volume" in d]
    assert states and all("band_peak" in d for d in states)
    assert all("band_peak" in d for d in hits)


@pytest.mark.slow
def test_a_failing_servo_bus_is_published_every_tick_and_its_restart_counted(daemon) -> None:
    zcfg, restarts = daemon.cfg.zenoh, daemon.counters["restarts"]
    with zenoh.open(session_config(zcfg, client=True)) as s:
        errors: list[dict] = []
        states: list[tuple[float, dict]] = []
        subs = [
            s.declare_subscriber("dtxd/sim/error", lambda m: errors.append(json.loads(m.payload.to_bytes()))),
            s.declare_subscriber(
                "dtxd/sim/state", lambda m: states.append((time.monotonic(), json.loads(m.payload.to_bytes())))
            ),
        ]
        assert wait_subscribed(daemon.bridge, "error", "state")
        daemon.devices.twins.bus.faults.drop = 40  # every reply lost, then the bus answers again
        wait_for(lambda: daemon.counters["restarts"] > restarts, 15)
        # Back in run, with the bus's error published, and a few ticks of run after.
        wait_for(lambda: daemon.mode == "run" and any(e["source"] == daemon.devices.bus.name for e in errors))
        wait_ticks(daemon, 5)
        for sub in subs:
            sub.undeclare()
    in_error = [(t, d) for t, d in states if d["mode"] == "error"]
    assert in_error, "the daemon never published mode error"
    assert all(d["angle"] is None and "servo bus" in d["reason"] for _, d in in_error)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(states)]
    assert max(gaps) < 0.5  # a tick is published every period, in error mode too
    assert any(e["source"] == daemon.devices.bus.name for e in errors)
    assert daemon.counters["restarts"] > restarts and daemon.mode == "run"


def test_torque_turned_off_under_the_daemon_holds_the_arm_until_a_person_clears(daemon) -> None:
    zcfg, restarts = daemon.cfg.zenoh, daemon.counters["restarts"]
    losses, failed = daemon.counters["torque_losses"], daemon.counters["failed_restarts"]
    for i in daemon.cfg.xm430.ids:
        daemon.devices.twins.bus.servo(i).set("torque_enable", 0)  # as another program on the bus would
    wait_for(lambda: daemon.mode == "estop")
    st = request(zcfg, "sim", "status", None)
    assert st["mode"] == "estop" and st["estop"] is True
    # One loss, published; the module's earlier bus faults may have left failed restarts, counted as they were.
    assert st["counters"]["torque_losses"] == losses + 1 and st["counters"]["failed_restarts"] >= failed
    assert wait_for(lambda: daemon.counters["restarts"] > restarts, 15)  # the bus restarted ...
    assert wait_ticks(daemon, 5)
    assert daemon.mode == "estop"  # ... yet nothing moves before the clear
    request(zcfg, "sim", "cmd/estop", {"estop": False})
    wait_for(lambda: daemon.mode == "run")
    assert daemon.mode == "run"
