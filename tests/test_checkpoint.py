"""The checkpoint as the source of truth: its control rate, and its settings against the config's."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import pytest
import torch

from dtxd.config import Config
from dtxd.control.trained import trained_settings
from dtxd.dtxnet.checkpoint import Checkpoint, CheckpointError
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from dtxd.settings import ConfigError
from tests.support.checkpoints import SHIPPED, variant

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def _with(cfg: Config, section: str, **values) -> Config:
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **values)})


def test_the_control_rate_is_saved_and_read_back(tmp_path: Path) -> None:
    assert Checkpoint(variant(tmp_path, control_rate=10.0)).control_rate == 10.0
    assert Checkpoint(variant(tmp_path, control_rate=None)).control_rate is None  # as saved before dtxd stored it


def test_a_bad_control_rate_is_refused(tmp_path: Path) -> None:
    data = torch.load(SHIPPED, weights_only=True)
    torch.save({**data, "control_rate": -15.0}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"control_rate must be a positive number of Hz, got -15\.0"):
        Checkpoint(tmp_path / "bad.pt")


def test_the_checkpoint_wins_over_keys_left_at_their_default(tmp_path: Path) -> None:
    ck = Checkpoint(variant(tmp_path, ImageConfig(threshold=60, farneback=(0.4, 3, 9, 3, 5, 1.1)), 10.0))
    got = trained_settings(Config(), ck)
    assert got.image == ck.image_config and got.calibration == ck.calibration and got.rate == 10.0


def test_a_key_set_to_another_value_is_refused_naming_it(tmp_path: Path) -> None:
    ck = Checkpoint(variant(tmp_path, control_rate=10.0))
    with pytest.raises(ConfigError) as err:
        trained_settings(_with(Config(), "image", threshold=50), ck)
    assert str(err.value) == (
        f"[image] threshold = 50 differs from the checkpoint's 40 ({ck.path}); remove it or pass --override-checkpoint"
    )
    cfg = _with(_with(Config(), "collect", rate=20.0), "image", farneback=(0.4, 2, 9, 3, 5, 1.1))
    with pytest.raises(ConfigError, match=r"farneback = \[0\.4, 2, 9, 3, 5, 1\.1\] differs .* \[0\.5, 2, 9, 3, 5"):
        trained_settings(cfg, ck)
    with pytest.raises(ConfigError, match=r"\[collect\] rate = 20\.0 differs from the checkpoint's 10\.0"):
        trained_settings(cfg, ck)


def test_a_calibration_equal_to_the_checkpoints_is_accepted_and_another_refused() -> None:
    ck = Checkpoint(SHIPPED)
    same = _with(Config(), "sound", **ck.calibration.as_dict())
    assert trained_settings(same, ck).calibration == ck.calibration
    with pytest.raises(ConfigError, match=r"\[sound\] v_ref = 0\.09 differs"):
        trained_settings(_with(same, "sound", v_ref=0.09), ck)


def test_the_override_takes_the_configs_values_with_a_warning(tmp_path: Path, caplog) -> None:
    ck = Checkpoint(variant(tmp_path, control_rate=10.0))
    cfg = _with(_with(Config(), "image", threshold=50), "sound", v_ref=0.09)
    with caplog.at_level(logging.WARNING, logger="dtxd"):
        got = trained_settings(cfg, ck, override=True)
    assert got.image == ImageConfig(threshold=50) and got.rate == 10.0
    assert got.calibration == SoundCalibration(ck.calibration.v_thre, 0.09)
    assert "[image] threshold = 50 differs from the checkpoint's 40" in caplog.text


def test_an_old_checkpoint_takes_the_configs_rate_with_a_warning(tmp_path: Path, caplog) -> None:
    old = Checkpoint(variant(tmp_path, control_rate=None))  # as saved before dtxd stored the rate
    with caplog.at_level(logging.WARNING, logger="dtxd"):
        got = trained_settings(_with(Config(), "collect", rate=12.0), old)
    assert got.rate == 12.0 and "does not store its control rate" in caplog.text


def test_without_a_checkpoint_the_config_is_used() -> None:
    cfg = _with(_with(Config(), "image", threshold=50), "sound", v_thre=0.004, v_ref=0.08)
    got = trained_settings(cfg, None)
    assert got.image == cfg.image and got.calibration == SoundCalibration(0.004, 0.08) and got.rate == 15.0
