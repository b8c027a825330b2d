"""`dtxd view` against `dtxd --sim` in a process of its own, on loopback; and `dtxd watch` when that daemon is killed.

The daemon runs the shipped default model. `dtxd view --save FILE.rrd --seconds 10` records what
the viewer would show; the recording is read back with rerun's own API (dtxd.view.readback).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dtxd.view.readback import column, rate, times
from tests.support.loopback import free_port, wait_for

ROOT = Path(__file__).parents[1]
CLI = [sys.executable, "-m", "dtxd.cli"]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """`dtxd --sim` on a free loopback port: (config path, process, its log)."""
    folder = tmp_path_factory.mktemp("view")
    cfg = folder / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    log = folder / "daemon.log"
    with log.open("w") as err:
        proc = subprocess.Popen([*CLI, "--config", str(cfg), "--sim"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    try:
        assert wait_for(lambda: "mode run" in log.read_text() or proc.poll() is not None, 120), log.read_text()
        assert proc.poll() is None, log.read_text()[-3000:]
        yield cfg, proc, log
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


@pytest.mark.slow
def test_view_save_records_the_image_silhouette_joints_and_o_at_the_tick_rate(daemon, tmp_path: Path) -> None:
    cfg, _, log = daemon
    rrd = tmp_path / "view.rrd"
    run = subprocess.run(
        [*CLI, "--config", str(cfg), "view", "--save", str(rrd), "--seconds", "10"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert run.returncode == 0, run.stdout + run.stderr + log.read_text()[-2000:]
    assert f"viewing dtxd/sim into {rrd}" in run.stdout
    logged = times(rrd)
    wanted = ["/camera", "/dtxnet/silhouette", "/dtxnet/flow", "/joints/angle/shoulder", "/joints/angle/elbow"]
    wanted += ["/o/target", "/o/predicted", "/o/measured", "/joints/torque/shoulder", "/timing/compute_ms"]
    for entity in wanted:
        t = logged.get(entity)
        assert t is not None, f"{entity} is not in the recording; it has {sorted(logged)}"
        assert t[-1] - t[0] > 8.0 and rate(t) >= 10.0, f"{entity}: {len(t)} rows over {t[-1] - t[0]:.1f} s"
    assert "/mode" in logged and "/plan/predicted" in logged
    horizons = column(rrd, "/plan/target", "BarChart:values")  # the whole horizon, T_control = 8, every tick
    assert len(horizons) >= 100 and all(h[0]["shape"] == [8] for h in horizons)


@pytest.mark.slow
def test_watch_and_view_say_so_and_exit_69_when_the_daemon_is_killed(daemon, tmp_path: Path) -> None:
    cfg, proc, _ = daemon
    out, rrd = tmp_path / "watch.out", tmp_path / "until-killed.rrd"
    with out.open("w") as f, (tmp_path / "view.out").open("w") as g:
        watch = subprocess.Popen([*CLI, "--config", str(cfg), "watch"], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        view = subprocess.Popen([*CLI, "--config", str(cfg), "view", "--save", str(rrd)], cwd=ROOT, stdout=g, stderr=g)
    try:
        assert wait_for(lambda: out.read_text().count("\ntick ") >= 5, 60), out.read_text()
        assert wait_for(lambda: "viewing dtxd/sim" in (tmp_path / "view.out").read_text(), 60)
        # The view, subscribed before it said so, records the ticks that watch shows from now on: 25 more.
        seen = out.read_text().count("\ntick ")
        assert wait_for(lambda: out.read_text().count("\ntick ") >= seen + 25, 60), out.read_text()
        os.kill(proc.pid, signal.SIGKILL)  # no clean exit: its Zenoh link just drops, no token is withdrawn
        killed = time.monotonic()
        assert watch.wait(timeout=15) == 69 and view.wait(timeout=15) == 69  # EX_UNAVAILABLE
        assert time.monotonic() - killed < 10
    finally:
        for p in (watch, view):
            if p.poll() is None:
                p.kill()
    lines = out.read_text().splitlines()
    assert "daemon dtxd/sim is gone" in lines and "is gone" in lines[-1]
    assert all(line.strip() for line in lines), "a blank line in watch's output"
    assert "daemon dtxd/sim is gone" in (tmp_path / "view.out").read_text()
    assert len(times(rrd)["/o/measured"]) > 20  # what it saw until then is a complete recording
