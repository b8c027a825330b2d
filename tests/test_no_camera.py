"""A model that needs no image runs without a camera; one that needs an image refuses to start without it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.drivers.d435_config import D435Config
from tests.support.daemon import wait_ticks
from tests.support.loopback import free_port, wait_for

MODELS = Path(__file__).resolve().parents[1] / "models"


def _cfg(tmp_path: Path, model: Path, **d435) -> Config:
    return dataclasses.replace(
        Config(),
        daemon=DaemonConfig(model=str(model), pattern="constant", state_dir=str(tmp_path / "state")),
        d435=D435Config(**d435),
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
    )


def test_the_default_1minus_strikes_with_the_camera_off(tmp_path: Path) -> None:
    daemon = Daemon(_cfg(tmp_path, MODELS / "default" / "dtxnet-1-.pt", enabled=False), sim=True)
    with running_in_thread(daemon):
        assert daemon.devices.camera is None and daemon.devices.twins.camera is None  # nothing is rendered
        assert wait_for(lambda: daemon.counters["hits"] >= 2, 20.0)  # Constant targets: one every 2 s
        assert wait_ticks(daemon, 15)
        status = daemon.status()
        assert status["mode"] == "run" and status["drivers"]["camera"]["state"] == "off"
        assert daemon.last.mode == "run"  # no "camera frame stale": a frame's age is not judged


def test_a_model_that_sees_images_refuses_the_camera_off_by_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\[d435\] enabled = false, but the model sees images"):
        Daemon(_cfg(tmp_path, MODELS / "dtxnet-3+.pt", enabled=False), sim=True)


def test_recording_without_a_camera_is_refused_before_anything_is_armed(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, MODELS / "default" / "dtxnet-1-.pt", enabled=False)
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, record=str(tmp_path / "runs")))
    with pytest.raises(ValueError, match=r"\[d435\] enabled = false, but the run records a dataset"):
        Daemon(cfg, sim=True)
    assert not (tmp_path / "runs").exists()
