"""The daemon on the twin, in real time, driven over Zenoh on loopback like a user would."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dtxd.cli import main
from dtxd.clients.client import ClientError, request
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.transport import session_config
from tests.support.daemon import wait_mode, wait_ticks
from tests.support.loopback import free_port, wait_for, wait_subscribed

PORT = free_port()  # one style of port picking: the OS's free loopback port


@pytest.fixture(scope="module")
def zcfg() -> ZenohConfig:
    return ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",))


@pytest.fixture(scope="module")
def daemon(small_model, zcfg):
    """`dtxd run --sim` in a thread of this process, until the module's tests are done."""
    cfg = dataclasses.replace(Config(), daemon=DaemonConfig(model=str(small_model), pattern="off"), zenoh=zcfg)
    with running_in_thread(Daemon(cfg, sim=True, seed=1)) as d:
        yield d
    assert d.devices.bus.state.value == "finalized"  # closed: torque off on the way out


def _collect(daemon: Daemon, zcfg: ZenohConfig, name: str, until: Callable[[list[dict]], bool]) -> list[dict]:
    """The messages on dtxd/sim/<name> until `until` holds of them (15 s at most)."""
    got: list[dict] = []
    with zenoh.open(session_config(zcfg, client=True)) as s:
        sub = s.declare_subscriber(f"dtxd/sim/{name}", lambda smp: got.append(json.loads(smp.payload.to_bytes())))
        assert wait_subscribed(daemon.bridge, name)
        wait_for(lambda: until(got), 15.0)
        sub.undeclare()
    return got


def test_status_names_the_robot_the_model_and_the_mode(daemon, zcfg) -> None:
    replies: list[dict] = []

    def says_run() -> bool:  # the only daemon alive is found by liveliness
        replies.append(request(zcfg, None, "status", None))
        return replies[-1]["mode"] == "run"

    # Just started, it may still hold safe while a sensor catches up (running_in_thread).
    assert wait_for(says_run, 10), replies[-1]
    st = replies[-1]
    assert st["ok"] and st["robot"] == "sim" and st["mode"] == "run"
    assert st["model"]["type"] == "3+" and len(st["model"]["sha256"]) == 64
    assert st["planner"]["preset"] == "ready" and st["controller"] == "DTXNET 3+ + ready posture"
    assert st["drivers"]["bus"]["state"] == "active"


def test_control_telemetry_arrives_at_15_hz_with_every_field(daemon, zcfg) -> None:
    arrived: list[float] = []

    def until(got: list[dict]) -> bool:  # 31 ticks: 2 s at 15 Hz
        arrived.extend(time.monotonic() for _ in range(len(got) - len(arrived)))
        return len(got) >= 31

    msgs = _collect(daemon, zcfg, "control", until)
    assert len(msgs) >= 31
    # 12 to 34 messages in 2 s: a loaded machine overruns; the rate itself is checked below
    assert 11 / 2 <= (len(arrived) - 1) / (arrived[-1] - arrived[0]) <= 33 / 2
    periods = (msgs[-1]["tick"] - msgs[0]["tick"]) + (msgs[-1]["overruns"] - msgs[0]["overruns"])
    assert periods / (msgs[-1]["time"] - msgs[0]["time"]) == pytest.approx(15.0, rel=0.15)
    m = msgs[-1]
    assert m["v"] == 1 and len(m["target"]) == 8 and len(m["predicted"]) == 8 and len(m["command"]) == 2
    assert all(abs(u) <= 0.3 for u in m["command"]) and m["compute_ms"] > 0
    # A command goes out one period after the snapshot of the frame it was computed from (u_opt(i=1)).
    latency = [x["sensor_to_command_ms"] for x in msgs if x["mode"] == "run" and x["sensor_to_command_ms"]]
    assert latency and 1e3 / 15 < np.median(latency) < 250
    ticks = [x["tick"] for x in msgs]
    assert ticks == sorted(ticks)


def test_a_target_is_scheduled_and_enters_the_horizon(daemon, zcfg) -> None:
    reply = request(zcfg, "sim", "cmd/target", {"volume": 1.5, "in": 0.4})
    assert reply["ok"] and reply["scheduled"] == 1
    msgs = _collect(daemon, zcfg, "control", lambda got: any(1.5 in m["target"] for m in got))
    assert any(1.5 in m["target"] for m in msgs)


def test_bad_commands_are_refused_by_get_and_published_for_put(daemon, zcfg) -> None:
    with pytest.raises(ClientError, match="'volume' must be in"):
        request(zcfg, "sim", "cmd/target", {"volume": 7, "in": 1})
    before = daemon.bridge.rejected
    errors: list[dict] = []
    with zenoh.open(session_config(zcfg, client=True)) as s:
        sub = s.declare_subscriber("dtxd/sim/error", lambda smp: errors.append(json.loads(smp.payload.to_bytes())))
        assert wait_subscribed(daemon.bridge, "error")
        s.put("dtxd/sim/cmd/target", b"{not json")
        s.put("dtxd/sim/cmd/estop", b'{"v": 1, "estop": "maybe"}')
        wait_for(lambda: len(errors) >= 2 and daemon.bridge.rejected >= before + 2)
        sub.undeclare()
    assert daemon.bridge.rejected == before + 2 and daemon.mode == "run"
    by_key = {e["key"]: e["error"] for e in errors}  # two keys: no order between them
    assert set(by_key) == {"dtxd/sim/cmd/target", "dtxd/sim/cmd/estop"}
    assert "not JSON" in by_key["dtxd/sim/cmd/target"]


def test_estop_holds_zero_torque_until_cleared(daemon, zcfg) -> None:
    assert request(zcfg, "sim", "cmd/estop", {"estop": True})["estop"] is True
    assert wait_mode(daemon, "estop")
    assert daemon.mode == "estop"
    msgs = _collect(daemon, zcfg, "control", lambda got: len(got) >= 8)  # half a second of ticks
    assert msgs and all(m["command"] == [0.0, 0.0] for m in msgs)
    request(zcfg, "sim", "cmd/estop", {"estop": False})
    assert wait_mode(daemon, "run")
    assert daemon.mode == "run"


def test_a_stale_camera_puts_the_daemon_in_safe_mode_and_it_recovers(daemon) -> None:
    daemon.devices.camera.deactivate()
    assert wait_mode(daemon, "safe")  # its frame is 0.3 s old
    assert wait_ticks(daemon, 3)  # a few ticks held in safe mode
    assert daemon.mode == "safe" and "camera" in daemon.reason
    assert np.allclose(daemon.last.command, 0.0)
    daemon.devices.camera.activate()
    assert wait_mode(daemon, "run")
    assert daemon.mode == "run"


def test_the_cli_clients_talk_to_the_daemon(daemon, zcfg, tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n')
    assert main(["--config", str(cfg), "pattern", "constant"]) == 0
    assert '"pattern": "constant"' in capsys.readouterr().out
    assert main(["--config", str(cfg), "target", "--volume", "1", "--in", "1"]) == 0
    assert main(["--config", str(cfg), "target", "--volume", "5", "--in", "1"]) == 65  # refused: EX_DATAERR
    assert "'volume' must be in" in capsys.readouterr().err
    assert main(["--config", str(cfg), "watch", "--seconds", "1"]) == 0
    assert "tick" in capsys.readouterr().out
    assert main(["--config", str(cfg), "pattern", "off"]) == 0


def test_a_client_without_a_daemon_says_so(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:9"]\n')
    assert main(["--config", str(cfg), "status"]) == 69  # EX_UNAVAILABLE
    assert "cannot reach a dtxd daemon" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("payload", "named"),
    [
        (b"{not json", "not JSON"),
        (b'{"v": 1, "volume": NaN, "in": 1}', "finite"),
        (b'{"v": 1, "volume": 1e9, "in": 1}', "must be in [0.0, 2.0]"),
        (b'{"v": 1, "volume": 1, "at": 1000}', "in the past"),
        (b'{"v": 1, "volume": "1", "in": 1}', "finite number"),
        (b'{"v": 1, "volume": 1, "in": 1, "pad": "' + b"x" * 1_000_000 + b'"}', "exceeds 4096"),
    ],
)
def test_each_bad_command_gets_an_error_reply_and_the_daemon_keeps_controlling(daemon, zcfg, payload, named) -> None:
    ticks = daemon.counters["ticks"]
    with zenoh.open(session_config(zcfg, client=True)) as s:
        replies = list(s.get("dtxd/sim/cmd/target", payload=payload, timeout=3.0))
    assert len(replies) == 1 and replies[0].err is not None
    assert named in json.loads(replies[0].err.payload.to_bytes())["error"]
    assert wait_ticks(daemon, 2)
    assert daemon.mode == "run" and daemon.counters["ticks"] > ticks


def test_a_sagging_servo_supply_shows_on_state_and_status_and_clears(daemon, zcfg) -> None:
    """The twin's supply of servo 2 at 9.0 V (below its 9.5 V Min Voltage Limit): a warning, not a stop."""
    servo = daemon.devices.twins.bus.servo(2)
    st = request(zcfg, "sim", "status", None)["servos"]
    assert st["ids"] == [1, 2] and st["voltage"] == [12.0, 12.0] and st["warning"] is False
    assert 25 <= min(st["temperature"]) <= max(st["temperature"]) <= 40 and st["hardware_error"] == [0, 0]
    assert st["limits"][0] == {"temperature": 80, "max_voltage": 16.0, "min_voltage": 9.5}
    servo.set_environment(voltage=9.0)
    try:
        # The poll runs once a second: the next state shows it within about a second.
        states = _collect(daemon, zcfg, "state", lambda got: bool(got) and got[-1]["servos"]["warning"])
        assert states[-1]["servos"]["voltage"] == [12.0, 9.0] and states[-1]["mode"] == "run"
        assert "servo 2: input voltage 9.0 V, below its Min Voltage Limit 9.5 V" in states[-1]["servos"]["warnings"][0]
        st = request(zcfg, "sim", "status", None)["servos"]
        assert st["warning"] is True and st["polls"] >= 2 and st["age"] < 3
    finally:
        servo.set_environment(voltage=12.0)
    states = _collect(daemon, zcfg, "state", lambda got: bool(got) and not got[-1]["servos"]["warning"])
    assert states[-1]["servos"]["warnings"] == []
