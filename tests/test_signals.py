"""Signals stop the daemon through the torque-off path (issue 23, item 8).

SIGHUP stops cleanly like SIGTERM (exit 0); SIGUSR1 and the other catchable fatal signals stop
the same way, then exit 128 + the signal's number. Each process test runs `dtxd run --sim` as
systemd would (NOTIFY_SOCKET) and signals it once it is READY.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dtxd.daemon.signals import StopSignals
from tests.support.loopback import free_port, wait_for
from tests.support.notify import Notifications


def _daemon(tmp_path: Path, notes: Notifications) -> tuple[subprocess.Popen, Path]:
    cfg, log = tmp_path / "dtxd.toml", tmp_path / "stderr.log"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[daemon]\nstate_dir = "{tmp_path}"\n')
    env = {**os.environ, "NOTIFY_SOCKET": notes.path}
    argv = [sys.executable, "-m", "dtxd.cli", "run", "--sim", "--config", str(cfg), "--status-every", "0"]
    with log.open("w") as err:
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=err)
    wait_for(lambda: _ready(notes) or proc.poll() is not None, 90)  # a daemon that fails to start ends the wait
    assert _ready(notes), log.read_text()[-3000:]
    return proc, log


def _ready(notes: Notifications) -> bool:
    return any(m == "READY=1" for _, m in notes.got)


@pytest.mark.parametrize(("sig", "rc"), [(signal.SIGHUP, 0), (signal.SIGUSR1, 128 + signal.SIGUSR1)])
def test_a_signal_stops_the_daemon_with_torque_off(tmp_path: Path, sig: signal.Signals, rc: int) -> None:
    notes = Notifications()
    proc, log = _daemon(tmp_path, notes)
    try:
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == rc
    finally:
        if proc.poll() is None:
            proc.kill()
        notes.close()
    err = log.read_text()
    assert f"{sig.name}: stopping, torque off" in err
    assert "torque off on servos" in err, err[-3000:]
    assert any(m == "STOPPING=1" for _, m in notes.got)


@pytest.mark.parametrize(("sig", "rc"), [(signal.SIGTERM, 0), (signal.SIGQUIT, 131), (signal.SIGUSR2, 140)])
def test_each_catchable_signal_sets_the_stop_and_its_exit_code(sig: signal.Signals, rc: int) -> None:
    signals = StopSignals()

    async def main() -> None:
        stop = asyncio.Event()
        signals.install(asyncio.get_running_loop(), stop)
        os.kill(os.getpid(), sig)
        await asyncio.wait_for(stop.wait(), 5)

    asyncio.run(main())  # asyncio.run closes the loop, and the handlers go with it
    assert signals.caught == sig and signals.exit_code == rc
    assert signal.getsignal(sig) in (signal.SIG_DFL, signal.default_int_handler)


def test_a_fatal_signal_keeps_its_exit_code_after_a_clean_one() -> None:
    signals = StopSignals()

    async def main() -> None:
        stop = asyncio.Event()
        signals.install(asyncio.get_running_loop(), stop)
        os.kill(os.getpid(), signal.SIGALRM)
        await asyncio.wait_for(stop.wait(), 5)
        os.kill(os.getpid(), signal.SIGTERM)  # the stop already under way: the failure stays the exit code
        await asyncio.sleep(0)

    asyncio.run(main())
    assert signals.exit_code == 128 + signal.SIGALRM
