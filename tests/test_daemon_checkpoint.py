"""The daemon runs with what its checkpoint was trained with: image pipeline, calibration, control rate."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtxd.cli import main
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.control.task import SLEW
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.perception.image import ImageConfig, silhouette
from tests.support.checkpoints import SHIPPED, variant
from tests.support.loopback import free_port, wait_for

SETTLED = math.ceil(0.5 / SLEW) + 1  # ticks until the first (at most half a period off the grid) lies on it
PORT = free_port()  # one style of port picking: the OS's free loopback port
PORT_1 = free_port()
PORT_2 = free_port()


def _config_file(folder: Path, port: int) -> Path:
    path = folder / "dtxd.toml"
    zenoh = f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
    path.write_text(f'[daemon]\nmodel = "{SHIPPED}"\n[image]\nthreshold = 50\n{zenoh}')
    return path


def test_dtxd_run_refuses_an_image_key_that_differs_from_the_shipped_checkpoint(tmp_path: Path, capsys) -> None:
    assert main(["--config", str(_config_file(tmp_path, PORT)), "run", "--sim", "--seconds", "1"]) == 78
    assert capsys.readouterr().err == (
        f"dtxd: error: [image] threshold = 50 differs from the checkpoint's 40 ({SHIPPED}); "
        "remove it or pass --override-checkpoint\n"
    )


@pytest.mark.slow
def test_dtxd_run_starts_with_the_override(tmp_path: Path) -> None:
    argv = ["--config", str(_config_file(tmp_path, PORT_1)), "run", "--sim", "--override-checkpoint"]
    proc = subprocess.run(
        [sys.executable, "-m", "dtxd.cli", *argv, "--seconds", "3"], capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[image] threshold = 50 differs from the checkpoint's 40" in proc.stderr
    assert "using the config's, as --override-checkpoint asks" in proc.stderr and "mode run" in proc.stderr


@pytest.mark.parametrize(("threshold", "override", "used"), [(40, False, 100), (60, True, 60)])
def test_the_running_daemon_perceives_and_ticks_as_its_checkpoint_says(
    tmp_path: Path, threshold: int, override: bool, used: int
) -> None:
    """A checkpoint of threshold 100 at 10 Hz; a config at the default yields, an overriding one wins."""
    ck = Checkpoint(variant(tmp_path, ImageConfig(threshold=100), control_rate=10.0))
    cfg = dataclasses.replace(
        Config(),
        image=ImageConfig(threshold=threshold),
        daemon=DaemonConfig(model=str(ck.path), pattern="constant"),
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT_2}",)),
    )
    seen, records = [], []

    def images() -> int:
        return sum(o is not None and o.image is not None for o in seen)

    with running_in_thread(Daemon(cfg, sim=True, seed=1, override_checkpoint=override)) as daemon:
        daemon.task.listeners.append(lambda rec, obs: seen.append(obs))
        daemon.tick_listeners.append(records.append)
        assert wait_for(lambda: images() >= 10 and len(records) >= SETTLED + 30, 30)  # 3 s at 10 Hz, settled
        background, status = daemon.devices.background, daemon.status()
    frames = [obs for obs in seen if obs is not None and obs.image is not None]
    assert len(frames) >= 10
    other = 100 if used != 100 else threshold
    for obs in frames:
        assert np.array_equal(obs.mask, silhouette(obs.image, background, ImageConfig(threshold=used)))
    assert any((obs.mask != silhouette(obs.image, background, ImageConfig(threshold=other))).any() for obs in frames)
    assert all(r.measured == float(ck.calibration.task_state(r.band_peak)) for r in records)
    # The first ticks slew onto the grid of the clock, by SLEW of a period each; from then on they
    # lie on it. Each tick's time is when it woke, up to tens of ms late under the suite's load: the
    # period is the time over the 30 periods between the first and the last, counted whole (an
    # overrun skips one).
    gaps = np.diff([r.t for r in records[SETTLED:]])
    periods = np.round(gaps / 0.1)
    assert periods.min() >= 1 and gaps.sum() / periods.sum() == pytest.approx(0.1, rel=0.01)
    assert status["trained"]["image"]["threshold"] == used and status["trained"]["control_rate"] == 10.0
