"""The TOML configuration: defaults, overrides, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from dtxd.config import Config, ConfigError, load, store_calibration
from dtxd.perception.task import SoundCalibration

SHIPPED = Path(__file__).parents[1] / "systemd" / "dtxd.toml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "dtxd.toml"
    path.write_text(text)
    return path


def test_no_file_gives_the_defaults() -> None:
    assert load(None) == Config()


def test_values_override_the_defaults_and_lists_become_tuples(tmp_path: Path) -> None:
    cfg = load(_write(tmp_path, '[xm430]\nport = "/dev/ttyUSB3"\nids = [7, 8]\n[train]\nepochs = 3\n'))
    assert cfg.xm430.port == "/dev/ttyUSB3" and cfg.xm430.ids == (7, 8)
    assert cfg.train.epochs == 3 and cfg.train.w_i == 30.0  # the rest keeps the paper's values


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[xm430]\nprot = 1\n", "xm430.prot: unknown key"),
        ('[train]\nepochs = "many"\n', "train.epochs: expected int"),
        ("[trian]\n", "unknown section [trian]"),
        ("[xm430]\nwatchdog = 500\n", "[xm430]: watchdog must be 1..127"),
        ("[control]\nN1 = 1\n", "[control]: bad control config"),
        ("[babble]\ntheta_min = 3\n", "babble.theta_min: expected a list"),
        ("[babble]\ntheta_min = [0.1, 0.2, 0.3]\n", "babble.theta_min: expected 2 values, got 3"),
        ("[image]\nfarneback = [0.5, 2.5, 9, 3, 5, 1.1]\n", "image.farneback[1]: expected int"),
        ("x = \n", "not valid TOML"),
    ],
)
def test_bad_values_name_the_file_and_the_key(tmp_path: Path, text: str, named: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load(path)
    assert named in str(err.value) and str(path) in str(err.value)


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no config file"):
        load(tmp_path / "nope.toml")


def test_calibration_is_stored_and_comments_survive(tmp_path: Path) -> None:
    path = _write(tmp_path, '# my robot\n[robot]\nid = "left"\n')
    assert load(path).sound.calibration() is None
    store_calibration(path, SoundCalibration(0.004, 0.09))
    assert "# my robot" in path.read_text()
    cfg = load(path)
    assert cfg.sound.calibration() == SoundCalibration(0.004, 0.09) and cfg.robot.id == "left"


def test_the_shipped_config_lists_the_defaults() -> None:
    assert load(SHIPPED) == Config()


def test_the_shipped_config_keeps_each_type_and_drives_the_image_pipeline() -> None:
    import numpy as np

    from dtxd.perception.image import ImageConfig, flow

    farneback = load(SHIPPED).image.farneback
    # 2.0 == 2, so equality alone missed this: OpenCV refuses a float pyramid level count.
    assert [type(v) for v in farneback] == [type(v) for v in ImageConfig().farneback]
    mask = np.zeros((64, 64), np.uint8)
    mask[20:40, 20:30] = 1
    moved = np.roll(mask, 2, axis=1)
    f = flow(mask, moved, load(SHIPPED).image)
    assert f.shape == (2, 64, 64) and f[0].max() > 0


def test_the_shipped_config_names_every_key() -> None:
    import dataclasses

    text = SHIPPED.read_text()
    for section in dataclasses.fields(Config):
        assert f"[{section.name}]" in text
        for key in dataclasses.fields(getattr(Config(), section.name)):
            assert f"\n{key.name} =" in text or f"# {key.name} =" in text, f"{section.name}.{key.name}"


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[xm430]\ntorque_limit = inf\n", "xm430.torque_limit: must be a finite number"),
        ("[xm430]\ntorque_limit = nan\n", "xm430.torque_limit: must be a finite number"),
        ("[xm430]\ntorque_limit = 5.0\n", "xm430.torque_limit: must be in [0.01, 1] N m, got 5"),
        ("[xm430]\ntorque_limit = 1.0\n[control]\nu_max = 3.0\n", "control.u_max: must be in [-1, 1] N m, got 3"),
        ("[control]\nu_max = 0.5\n", "control.u_max = 0.5 N m is beyond xm430.torque_limit = 0.3 N m"),
        ("[babble]\nu_min = -0.5\n", "babble.u_min = -0.5 N m is beyond xm430.torque_limit = 0.3 N m"),
        ("[daemon]\nstale_frame = 1e9\n", "daemon.stale_frame: must be in [0.01, 1] s, got 1e+09"),
        ("[collect]\nrate = 1e6\n", "collect.rate: must be in [1, 100] Hz, got 1e+06"),
        ("[babble]\ntheta_max = [0.6, inf]\n", "babble.theta_max[1]: must be a finite number"),
        ("[babble]\ntheta_min = [0.7, -1.5]\n", "babble.theta_min (0.7, -1.5) must be below babble.theta_max"),
        ("[image]\nfarneback = [1.5, 2, 9, 3, 5, 1.1]\n", "image.farneback[0]: must be in [0.1, 0.9]"),
    ],
)
def test_unsafe_or_non_finite_limits_are_refused_naming_the_key(tmp_path: Path, text: str, named: str) -> None:
    with pytest.raises(ConfigError) as err:
        load(_write(tmp_path, text))
    assert named in str(err.value)
    assert str(tmp_path) in str(err.value)


def test_every_float_key_has_a_documented_range() -> None:
    import dataclasses
    import typing

    from dtxd.config import RANGES

    docs = (Path(__file__).parents[1] / "docs" / "config.md").read_text()
    cfg = Config()
    for section in dataclasses.fields(Config):
        value = getattr(cfg, section.name)
        hints = typing.get_type_hints(type(value))
        for f in dataclasses.fields(value):
            if float in typing.get_args(hints[f.name]) or hints[f.name] is float:
                key = f"{section.name}.{f.name}"
                keys = [k for k in RANGES if k == key or k.startswith(f"{key}[")]
                assert keys, f"{key} has no range"
                assert all(f"`{k}`" in docs for k in keys), f"{key}'s range is not in docs/config.md"


def test_the_config_imports_without_torch_zenoh_or_pyrealsense2() -> None:
    import subprocess
    import sys

    heavy = "{'torch', 'zenoh', 'pyrealsense2'}"
    check = f"import sys, dtxd.config; print(sorted({heavy} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", f"importing dtxd.config imported {out.stdout.strip()}"


def test_relative_paths_in_a_config_file_resolve_against_its_folder(tmp_path: Path) -> None:
    folder = tmp_path / "etc"
    folder.mkdir()
    text = '[daemon]\nmodel = "models/mine.pt"\nstate_dir = "state"\n[collect]\nout = "/data/runs"\n'
    cfg = load(_write(folder, text))
    assert cfg.daemon.model == str(folder / "models" / "mine.pt") and cfg.daemon.state_dir == str(folder / "state")
    assert cfg.collect.out == "/data/runs"  # an absolute path stays as it is


def test_the_default_model_is_the_shipped_one_inside_the_package() -> None:
    from dtxd import assets

    path = Path(Config().daemon.model)
    assert path == assets.path(assets.DEFAULT_MODEL) and path.is_file() and path.is_absolute()


def test_the_config_comes_from_the_option_then_dtxd_config(tmp_path: Path, monkeypatch) -> None:
    from dtxd.cli import _parser, config_path

    mine = _write(tmp_path, '[robot]\nid = "arm1"\n')
    monkeypatch.setenv("DTXD_CONFIG", str(mine))
    assert config_path(_parser().parse_args(["status"])) == mine
    other = tmp_path / "other.toml"
    assert config_path(_parser().parse_args(["--config", str(other), "status"])) == other
    monkeypatch.delenv("DTXD_CONFIG")
    assert config_path(_parser().parse_args(["status"])) in (None, Path("/etc/dtxd/dtxd.toml"))
