"""Real-time scheduling of the control path ([daemon] rt_priority, dtxd.daemon.realtime) on the real daemon.

`dtxd run --sim` in a subprocess, its status queried over Zenoh: with the right (this machine's
tests run as root: SCHED_FIFO is granted) the control thread and the servo bus thread run
SCHED_FIFO and the memory is locked; without it (CAP_SYS_NICE dropped from the bounding set
before exec, RLIMIT_RTPRIO 0) the daemon runs as before and says so once.
"""

from __future__ import annotations

import ctypes
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from dtxd.config import ZenohConfig
from tests.support.loopback import free_port, wait_for

ROOT = Path(__file__).parents[1]
PR_CAPBSET_DROP, CAP_SYS_NICE = 24, 23

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="the with-right case needs root (or CAP_SYS_NICE)")


def _no_realtime_right() -> None:
    """In the child before exec: no CAP_SYS_NICE after exec, and an RLIMIT_RTPRIO of 0."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP, CAP_SYS_NICE)")
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))


def _status(port: int) -> dict | None:
    from dtxd.clients.client import request

    try:
        return request(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), None, "status", None)
    except Exception:  # not up yet
        return None


def _run(tmp_path: Path, priority: int, preexec=None) -> tuple[dict, str]:
    port = free_port()
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n[daemon]\nrt_priority = {priority}\n')
    log = tmp_path / "stderr"
    env = {**os.environ, "STATE_DIRECTORY": str(tmp_path)}
    cmd = [sys.executable, "-m", "dtxd.cli", "run", "--config", str(cfg), "--sim"]
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=err, stderr=err, env=env, cwd=ROOT, preexec_fn=preexec)
    try:
        got: dict = {}

        def scheduled() -> bool:
            s = _status(port)
            # In run, not only started: a control path that starved the mic's thread would stay safe.
            if s and s.get("scheduling") is not None and s.get("last_tick") and s.get("mode") == "run":
                got.update(s)
                return True
            return proc.poll() is not None

        assert wait_for(scheduled, 120), log.read_text()[-3000:]
        assert proc.poll() is None, log.read_text()[-3000:]
        policies = []  # of each thread, as the kernel has it (/proc/PID/task/TID/stat field 41)
        for task in Path(f"/proc/{proc.pid}/task").iterdir():
            policies.append(int((task / "stat").read_text().rsplit(")", 1)[1].split()[38]))
        got["_kernel"] = policies
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return got, log.read_text()


@pytest.mark.slow
def test_with_the_right_the_control_path_runs_sched_fifo(tmp_path: Path) -> None:
    status, log = _run(tmp_path, 10)
    s = status["scheduling"]
    assert s["policy"] == "fifo" and s["priority"] == 10 and s["requested"] == 10, s
    assert "control" in s["threads"] and any(t.startswith("xm430-bus") for t in s["threads"]), s
    assert s["memory_locked"] is True, s
    assert status["_kernel"].count(1) >= 2, status["_kernel"]  # SCHED_FIFO = 1: control and the bus thread
    assert sum("scheduling: SCHED_FIFO 10" in line for line in log.splitlines()) == 1, log[-2000:]
    assert status["mode"] == "run"


@pytest.mark.slow
def test_without_the_right_the_daemon_runs_as_before_and_says_so_once(tmp_path: Path) -> None:
    status, log = _run(tmp_path, 10, preexec=_no_realtime_right)
    s = status["scheduling"]
    assert s["policy"] == "other" and s["priority"] == 0 and s["requested"] == 10, s
    assert "no real-time right" in s["reason"] and "RLIMIT_RTPRIO 0" in s["reason"], s
    assert 1 not in status["_kernel"], status["_kernel"]  # no SCHED_FIFO thread
    assert sum("scheduling:" in line for line in log.splitlines()) == 1, log[-2000:]
    assert status["mode"] == "run" and status["last_tick"]["tick"] >= 0


def test_off_by_default(tmp_path: Path) -> None:
    from dtxd.config import DaemonConfig
    from dtxd.daemon import realtime

    assert DaemonConfig().rt_priority == 0
    got = realtime.enter(0)
    assert got["policy"] == "other" and "off" in got["reason"]
    assert realtime.current()["policy"] in ("other", "idle", "batch", "5", "3")
