"""`dtxd --sim` as systemd runs it: a process that notifies READY and WATCHDOG, and stops on SIGTERM."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from dtxd.config import ZenohConfig
from dtxd.transport import session_config
from tests.support.loopback import free_port, wait_for
from tests.support.notify import Notifications

PORT = free_port()  # one style of port picking: the OS's free loopback port
PORT_1 = free_port()
PORT_2 = free_port()


def _start_sim(cfg: Path, notes: Notifications, log: Path, **popen) -> subprocess.Popen:
    """`dtxd --config CFG --sim` as systemd starts it, its stderr into `log`."""
    with log.open("w") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "dtxd.cli", "--config", str(cfg), "--sim"],
            env={**os.environ, "NOTIFY_SOCKET": notes.path},
            stdout=subprocess.DEVNULL,
            stderr=err,
            **popen,
        )


@pytest.mark.slow
def test_dtxd_sim_is_ready_pings_the_watchdog_drums_and_stops_on_sigterm(small_model: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[daemon]\nmodel = "{small_model}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n')
    notes = Notifications()
    log = tmp_path / "daemon.log"
    proc = _start_sim(cfg, notes, log)
    try:
        assert notes.wait_for("READY=1", 90), log.read_text()[-3000:]
        ready_at = next(t for t, m in notes.got if m == "READY=1")

        def pings() -> list[float]:  # in the second after READY
            return [t for t, m in notes.got if m == "WATCHDOG=1" and ready_at < t < ready_at + 1.0]

        wait_for(lambda: len(pings()) >= 10 or time.monotonic() > ready_at + 1.5, 5.0)
        assert len(pings()) >= 10  # every tick at 15 Hz
        control: list[dict] = []
        zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",))
        with zenoh.open(session_config(zcfg, client=True)) as s:
            sub = s.declare_subscriber("dtxd/sim/control", lambda m: control.append(json.loads(m.payload.to_bytes())))
            # 12 ticks and a Constant hit in the horizon (one every 2 s)
            wait_for(lambda: len(control) >= 12 and any(max(m["target"]) == 1.0 for m in control), 30.0)
            sub.undeclare()
        # 15 Hz on the deadline clock: every period is either a tick or a counted overrun.
        periods = (control[-1]["tick"] - control[0]["tick"]) + (control[-1]["overruns"] - control[0]["overruns"])
        assert periods / (control[-1]["time"] - control[0]["time"]) == pytest.approx(15.0, rel=0.15)
        assert len(control) >= 12
        assert any(max(m["target"]) == 1.0 for m in control)  # the Constant pattern runs by default
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        assert notes.wait_for("STOPPING=1", 2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        notes.close()
    text = log.read_text()
    assert "torque off on servos [1, 2]" in text
    assert "[sim run]" in text  # the log carries the robot and the mode


@pytest.mark.slow
def test_ctrl_c_on_dtxd_sim_stops_it_cleanly_with_the_torque_off(small_model: Path, tmp_path: Path) -> None:
    # Ctrl-C in a terminal signals the whole process group, the servo twin's server with it.
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[daemon]\nmodel = "{small_model}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT_2}"]\n')
    notes = Notifications()
    log = tmp_path / "daemon.log"
    proc = _start_sim(cfg, notes, log, start_new_session=True)
    try:
        assert notes.wait_for("READY=1", 90), log.read_text()[-3000:]
        # A second of control first: a watchdog ping a tick, 15 of them.
        assert wait_for(lambda: sum(m == "WATCHDOG=1" for _, m in notes.got) >= 15, 30.0), log.read_text()[-3000:]
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        notes.close()
    text = log.read_text()
    assert "torque off on servos [1, 2]" in text
    # The start (camera, microphone, model) takes longer than the 500 ms Bus Watchdog: it is armed
    # by the first command, so nothing expired; and the twin answered until the torque was off.
    for fault in ("Watchdog expired", "no status packet", "Traceback", "ERROR"):
        assert fault not in text, text[-3000:]


@pytest.mark.slow
def test_a_slow_optimiser_overruns_are_counted_and_the_loop_skips_ahead(small_model: Path, tmp_path: Path) -> None:
    # A real optimisation made slow by its settings: 300 candidates a round over 60 steps, every tick
    # (the paper's planner: the ready posture would not plan without a target).
    cfg = tmp_path / "slow.toml"
    port = PORT_1
    cfg.write_text(
        f'[daemon]\nmodel = "{small_model}"\npattern = "off"\n[control]\nT_control = 60\nN1 = 300\nN2 = 300\n'
        '[planner]\npreset = "paper"\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "dtxd.cli", "--config", str(cfg), "run", "--sim", "--seconds", "40"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    seen: list[tuple[float, dict]] = []

    def planned(sample: zenoh.Sample) -> None:
        # Only ticks that plan: until the camera's first frame the loop holds the arm safe, at full rate.
        doc = json.loads(sample.payload.to_bytes())
        if doc["mode"] == "run":
            seen.append((time.monotonic(), doc))

    try:
        zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(seen) < 4:
            try:
                with zenoh.open(session_config(zcfg, client=True)) as s:
                    sub = s.declare_subscriber("dtxd/sim/control", planned)
                    wait_for(lambda: len(seen) >= 4, max(0.0, deadline - time.monotonic()))
                    sub.undeclare()
            except zenoh.ZError:  # not listening yet
                time.sleep(0.5)  # the pause between tries to connect: a poll interval
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    assert len(seen) >= 4
    for (_, a), (_, b) in itertools.pairwise(seen):
        # Each slow tick is counted with the periods it skipped: the tick's time moved on by them all.
        skipped, periods = b["overruns"] - a["overruns"], (b["time"] - a["time"]) * 15
        assert skipped >= 1 and abs(skipped + 1 - periods) <= 1.0, (a, b)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(seen)]
    assert min(gaps) > 0.8 / 15  # it skips ahead and never bursts to catch up
    assert all(m["slack_ms"] < 0 for _, m in seen[1:])
