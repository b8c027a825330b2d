"""Shared fixtures: one twin world per test module (building the model takes ~50 ms)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zarr

from dtxd.dataset import open_run
from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.data import split_windows
from dtxd.dtxnet.model import DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, train
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import calibrate
from sim.world import World


@pytest.fixture(scope="session", autouse=True)
def private_state_dir(tmp_path_factory) -> Path:
    """Daemons started by the tests (in process or as children) keep their e-stop in a folder of the session's."""
    path = tmp_path_factory.mktemp("state")
    os.environ.pop("STATE_DIRECTORY", None)
    os.environ["XDG_STATE_HOME"] = str(path)
    return path / "dtxd"


@pytest.fixture
def world():
    w = World(seed=0)
    yield w
    w.close()


KILL_AT = 900  # steps: 60 s of babbling at 15 Hz


@pytest.fixture(scope="session")
def killed_run(tmp_path_factory) -> tuple[Path, int]:
    """A run of `dtxd collect --sim` killed with SIGKILL; its path and the steps flushed before."""
    folder = tmp_path_factory.mktemp("collect")
    path, log = folder / "babble.zarr", folder / "collect.log"
    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dtxd.cli", "collect", "--sim", "--steps", "4500", "--out", str(path)],
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    deadline = time.monotonic() + 120
    flushed = 0
    try:
        while flushed < KILL_AT and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
            if (path / "zarr.json").exists():
                flushed = int(zarr.open_group(str(path), mode="r").attrs.get("n_steps", 0))
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert flushed >= KILL_AT, f"collection stopped early (rc {proc.returncode}): {log.read_text()[-2000:]}"
    return path, flushed


@pytest.fixture(scope="session")
def small_model(killed_run, tmp_path_factory) -> Path:
    """A 3+ DTXNET trained for a few epochs on the session's twin run."""
    run = open_run(killed_run[0])
    cal = calibrate(run.arrays["v"])
    cfg = TrainConfig(epochs=3, train_fraction=0.6)
    windows = split_windows([run], cfg.T_train, cal, cfg.train_fraction)
    path = tmp_path_factory.mktemp("model") / "dtxnet-3+.pt"
    checkpoint.save(
        path, train(DTXNetConfig(type="3+"), windows, cfg), cfg, windows.normalisation, cal, ImageConfig(), []
    )
    return path
