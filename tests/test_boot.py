"""Issue 32, boot and logs: under journald every line has its priority (a fatal error and a crash too), a normal
stop is info, every run ends with a closing summary, and a daemon started before its servo bus waits for it
(mode `waiting`, READY=1 with the reason, the watchdog kept) instead of failing, then runs."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dtxd.config import ZenohConfig
from dtxd.daemon.buswait import Keepalive, probe, wait_for_bus
from dtxd.drivers.base import DeviceNotFound
from dtxd.drivers.xm430 import XM430Config
from tests.support.loopback import free_port, wait_for
from tests.support.notify import Notifications

ROOT = Path(__file__).parents[1]
PRIORITY = re.compile(r"<[0-7]>")


def _journal_popen(args: list[str], log: Path, env: dict | None = None, **popen) -> subprocess.Popen:
    """`python -m dtxd.cli ARGS` with stderr on `log`, and JOURNAL_STREAM naming that file as systemd names its
    stream (so `under_journal()` holds in the child); stdout on the same file, as a unit's both go to journald."""
    with log.open("w") as err:
        st = os.fstat(err.fileno())
        env = {**os.environ, **(env or {}), "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        cmd = [sys.executable, "-m", "dtxd.cli", *args]
        return subprocess.Popen(cmd, stdout=err, stderr=err, env=env, cwd=ROOT, **popen)


def _lines(log: Path) -> list[str]:
    return [line for line in log.read_text().splitlines() if line.strip()]


def _all_prefixed(lines: list[str]) -> None:
    raw = [line for line in lines if not PRIORITY.match(line)]
    assert lines and not raw, f"lines without a priority: {raw[:10]}"


# -- journald ------------------------------------------------------------------------------------
def test_under_the_journal_a_fatal_config_error_is_one_line_at_err(tmp_path: Path) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text("[daemon]\nmodel = 3\n")  # wrong type: exit 78, EX_CONFIG
    log = tmp_path / "stderr"
    proc = _journal_popen(["--config", str(cfg), "--sim", "--seconds", "1"], log)
    assert proc.wait(timeout=120) == 78
    lines = _lines(log)
    _all_prefixed(lines)
    assert lines == [f"<3>dtxd: error: {cfg}: daemon.model: expected str, got 3"]


def test_under_the_journal_a_usage_error_is_at_err(tmp_path: Path) -> None:
    log = tmp_path / "stderr"
    proc = _journal_popen(["run", "--bogus"], log)
    assert proc.wait(timeout=120) == 2
    lines = _lines(log)
    _all_prefixed(lines)
    assert lines[-1].startswith("<3>dtxd: error: unrecognized arguments: --bogus")


@pytest.mark.slow
def test_under_the_journal_a_crash_is_err_on_every_line_of_its_traceback(tmp_path: Path) -> None:
    # A real crash, no mock: the twin's MuJoCo refuses an unknown MUJOCO_GL with a RuntimeError at its
    # import, which no exit code of dtxd's covers; the daemon is past its start (Zenoh open) by then.
    log = tmp_path / "stderr"
    proc = _journal_popen(["--sim", "--seconds", "5"], log, env={"MUJOCO_GL": "not-a-backend"})
    assert proc.wait(timeout=120) == 1  # Python's exit status of an uncaught exception
    lines = _lines(log)
    _all_prefixed(lines)
    start = lines.index("<3>Traceback (most recent call last):")
    assert all(line.startswith("<3>") for line in lines[start:]), lines[start:]
    assert lines[-1] == "<3>RuntimeError: invalid value for environment variable MUJOCO_GL: not-a-backend"
    assert any(line.startswith("<6>") and "run ended (error)" in line for line in lines[:start])


@pytest.mark.slow
def test_under_the_journal_a_sigterm_stop_is_info_and_every_line_has_a_priority(tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    notes = Notifications()
    log = tmp_path / "stderr"
    proc = _journal_popen(["--config", str(cfg), "--sim"], log, env={"NOTIFY_SOCKET": notes.path})
    try:
        assert notes.wait_for("READY=1", 90), log.read_text()[-3000:]
        assert wait_for(lambda: sum(m == "WATCHDOG=1" for _, m in notes.got) >= 15, 30)  # a second of control
        proc.send_signal(signal.SIGTERM)  # systemctl stop
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        notes.close()
    lines = _lines(log)
    _all_prefixed(lines)
    assert any(re.fullmatch(r"<6>\[sim \w+\] dtxd\.daemon\.signals: SIGTERM: stopping, torque off", x) for x in lines)
    assert not any("SIGTERM" in line and not line.startswith("<6>") for line in lines)
    [end] = [line for line in lines if "run ended" in line]
    assert end.startswith("<6>") and "run ended (SIGTERM)" in end


# -- the closing summary -------------------------------------------------------------------------
@pytest.mark.slow
def test_a_run_off_a_terminal_ends_with_its_closing_summary(tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    log = tmp_path / "run.log"
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    with log.open("w") as out:  # `dtxd --sim --seconds 8 > run.log 2>&1`: no terminal, no status line
        proc = subprocess.run(
            [sys.executable, "-m", "dtxd.cli", "--config", str(cfg), "--sim", "--seconds", "8"],
            stdout=out,
            stderr=out,
            env=env,
            cwd=ROOT,
            timeout=120,
        )
    text = log.read_text()
    assert proc.returncode == 0, text[-3000:]
    [end] = [line for line in text.splitlines() if "run ended" in line]
    found = re.search(
        r" INFO \[sim stopped\] dtxd: run ended \(--seconds 8\) after ([\d.]+) s: asked (\d+), landed (\d+) "
        r"\(\+-1 step\), unrequested (\d+) \| overruns (\d+) \| compute p99 ([\d.]+) ms \| time in mode: (.*)$",
        end,
    )
    assert found, end
    total, asked, landed, _, _, p99 = (float(x) for x in found.groups()[:6])
    modes = {m: float(s) for m, s in re.findall(r"(\w+) ([\d.]+) s", found[7])}
    assert list(modes)[:2] == ["starting", "run"], end  # the daemon's start, then control's modes
    assert total >= 8.0 and 3.0 < modes["run"] <= total and sum(modes.values()) <= total + 0.5
    assert asked >= 2 and 0 <= landed <= asked and p99 > 0  # the twin's Constant pattern: a hit every 2 s


# -- the wait for the servo bus ------------------------------------------------------------------
def test_probe_names_a_missing_port_and_servos_that_do_not_answer(tmp_path: Path) -> None:
    missing = tmp_path / "dynamixel"
    assert f"cannot open servo port {missing}: No such file or directory" in probe(XM430Config(port=str(missing)))
    master, slave = os.openpty()  # a port that opens, where nothing answers: an adapter with the servo supply off
    name = os.ttyname(slave)
    try:
        reason = probe(XM430Config(port=name, retries=0))
    finally:
        os.close(master)
        os.close(slave)
    assert reason.startswith(f"no answer from servos 1, 2 on {name} at 1000000 bit/s (servo supply off?")


def test_the_wait_logs_once_then_every_repeat_and_gives_up_after_bus_wait(tmp_path: Path, caplog) -> None:
    cfg = XM430Config(port=str(tmp_path / "dynamixel"))
    reasons: list[str] = []

    async def wait() -> None:
        await wait_for_bus(cfg, 0.6, asyncio.Event(), reasons.append, retry=0.05, repeat=0.25)

    with caplog.at_level(logging.INFO, logger="dtxd"), pytest.raises(DeviceNotFound, match=r"gave up after 1 s"):
        asyncio.run(wait())
    assert len(reasons) == 1 and "No such file or directory" in reasons[0]  # one mode change, not one a try
    waiting = [r for r in caplog.records if r.getMessage().startswith("waiting for the servo bus")]
    still = [r for r in caplog.records if r.getMessage().startswith("still waiting for the servo bus")]
    assert len(waiting) == 1 and waiting[0].levelno == logging.WARNING
    assert 1 <= len(still) <= 3 and all(r.levelno == logging.INFO for r in still)


def test_a_stop_ends_the_wait_and_the_keepalive_pings_until_closed(tmp_path: Path) -> None:
    cfg = XM430Config(port=str(tmp_path / "dynamixel"))
    pings: list[float] = []
    keepalive = Keepalive(lambda m: pings.append(time.monotonic()), every=0.05)

    async def wait() -> float:
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(0.5, stop.set)
        return await wait_for_bus(cfg, 0.0, stop, lambda _: keepalive.start(), retry=0.05)

    try:
        waited = asyncio.run(wait())
    finally:
        keepalive.close()
    assert 0.4 < waited < 5.0
    assert len(pings) >= 5
    n = len(pings)
    time.sleep(0.2)
    assert len(pings) == n  # closed: no more pings


def _status(port: int) -> dict:
    from dtxd.clients.client import request

    return request(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), None, "status", None)


@pytest.mark.slow
@pytest.mark.cores(2)
def test_a_daemon_started_before_its_servo_port_waits_then_runs_when_it_comes(tmp_path: Path) -> None:
    # The robot: the twins in a process of their own (`dtxd twin`), serving only addresses.
    # The daemon is a plain `dtxd run`, its config naming only addresses. Its servo port is a link that does
    # not exist yet, as /dev/dynamixel before the U2D2 enumerates, and comes 60 s after the start (by
    # then systemd's StartLimitBurst=5 with RestartSec=3 would have failed the unit for good).
    twin = subprocess.Popen(
        [sys.executable, "-m", "dtxd.cli", "twin", str(tmp_path / "twin")],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "twin.log").open("w"),
        cwd=ROOT,
        text=True,
    )
    notes = Notifications()
    proc = None
    try:
        robot = json.loads(twin.stdout.readline())
        link, zport = tmp_path / "dynamixel", free_port()
        cfg = tmp_path / "dtxd.toml"
        cfg.write_text(
            f'[xm430]\nport = "{link}"\n[mic]\ndevice = "{robot["mic_device"]}"\n[d435]\nenabled = false\n'
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\n'
        )
        log = tmp_path / "daemon.log"
        env = {"NOTIFY_SOCKET": notes.path, **robot["environment"]}
        proc, started = _journal_popen(["run", "--config", str(cfg)], log, env=env), time.monotonic()
        # Up and waiting: READY=1 with the reason as its STATUS=, and the status queryable says so.
        assert notes.wait_for("READY=1", 90), log.read_text()[-3000:]
        status = next(m for _, m in notes.got if m.startswith("STATUS="))
        assert status.startswith("STATUS=waiting for the servo bus: cannot open servo port") and str(link) in status
        doc = _status(zport)
        assert doc["mode"] == "waiting" and str(link) in doc["reason"], doc
        ready = time.monotonic()
        assert wait_for(lambda: time.monotonic() > ready + 6.0 or proc.poll() is not None, 10.0)
        assert proc.poll() is None, log.read_text()[-3000:]  # still waiting, not failed
        assert _status(zport)["mode"] == "waiting"
        pings = [t for t, m in notes.got if m == "WATCHDOG=1" and ready < t < ready + 6.0]
        assert len(pings) >= 8  # every 0.5 s: the unit's WatchdogSec=2 holds from READY=1 on
        gaps = [b - a for a, b in zip([ready, *pings], pings, strict=False)]
        assert max(gaps) < 1.5, gaps
        # The servo supply comes up a minute after the daemon started: it opens the bus and runs, with no restart.
        assert wait_for(lambda: time.monotonic() > started + 60.0 or proc.poll() is not None, 70.0)
        assert proc.poll() is None and _status(zport)["mode"] == "waiting", log.read_text()[-3000:]
        link.symlink_to(robot["servo_port"])
        assert wait_for(lambda: _status(zport)["mode"] == "run", 60), log.read_text()[-3000:]
        assert any(m.startswith("STATUS=controlling wadaiko") for _, m in notes.got)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        twin.send_signal(signal.SIGTERM)
        try:
            twin.wait(timeout=20)
        except subprocess.TimeoutExpired:
            twin.kill()
        notes.close()
    lines = _lines(log)
    _all_prefixed(lines)
    [waiting] = [x for x in lines if "waiting for the servo bus (until it answers, every 2 s)" in x]
    assert waiting.startswith("<4>[wadaiko waiting] dtxd: ") and str(link) in waiting
    assert any(re.search(r"<6>.*servo bus on .* answers after (5\d s|1 min \d+ s) of waiting", x) for x in lines), lines
    assert "torque off on servos [1, 2]" in log.read_text()
    [end] = [x for x in lines if "run ended (SIGTERM)" in x]
    assert re.search(r"time in mode: starting [\d.]+ s, waiting [\d.]+ s, run [\d.]+ s", end), end
