"""Issue 23, items 5, 6 and the bad-input table: one line naming the problem, exit 2, nothing lost.

Each case is run through `dtxd.cli.main` in this process (or `dtxd.config.load` and Checkpoint
where the command would only add its own start-up): it must end with the config or data exit
code 2 and one line on stderr that names the key, the file or the array, never a traceback.
A daemon is always started with --seconds 1: an input that is wrongly accepted then ends the
test in a second with exit 0, instead of running the twin until the suite's timeout.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dtxd.cli import _COMMANDS, EX_CONFIG, EX_DATAERR, _parser, _sim_is_run, main
from dtxd.config import ConfigError, check_record, load
from dtxd.dataset import DatasetWriter, Step
from dtxd.dtxnet.checkpoint import Checkpoint, CheckpointError
from tests.support.checkpoints import SHIPPED
from tests.support.loopback import free_port

REPO = Path(__file__).resolve().parents[1]
ROOT = os.geteuid() == 0  # chmod does not stop root's writes: a path under a regular file fails for anyone


def _config(tmp_path: Path, text: str, name: str = "dtxd.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _one_line(capsys) -> str:
    """The single line the command wrote to stderr (the logging lines of a start-up excepted)."""
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("dtxd: error: ") or "Traceback" in x]
    assert len(lines) == 1, lines
    return lines[0]


def _refused(capsys, argv: list[str], *named: str, code: int = EX_CONFIG) -> str:
    """Run the command: exit `code` (sysexits: 78 config, 65 data) and one error line naming each of `named`."""
    assert main(argv) == code
    line = _one_line(capsys)
    assert all(n in line for n in named), line
    return line


# -- 5: robot ids --------------------------------------------------------------------------------
@pytest.mark.parametrize("robot", ["*", "x/../../escaped", "", "a#b?c", "$*", "Wadaiko", "a" * 65])
def test_a_robot_id_that_is_not_a_plain_name_is_refused_at_load(tmp_path: Path, robot: str) -> None:
    path = _config(tmp_path, f'[robot]\nid = "{robot}"\n')
    with pytest.raises(ConfigError) as err:
        load(path)
    assert "[robot] id" in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value)


def test_plain_robot_ids_load(tmp_path: Path) -> None:
    for robot in ("left", "arm_2-b", "0", "a" * 64):
        assert load(_config(tmp_path, f'[robot]\nid = "{robot}"\n')).robot.id == robot


def test_a_client_refuses_a_wildcard_robot(capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["status", "--robot", "*"])
    assert exit_.value.code == 2 and "--robot = '*' must match" in capsys.readouterr().err


# -- 6: rates ------------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", ["true", "0.5", "1000", "nan", '"15"'])
def test_a_collect_rate_outside_1_to_100_hz_is_refused(tmp_path: Path, rate: str) -> None:
    with pytest.raises(ConfigError, match=r"collect\.rate"):
        load(_config(tmp_path, f"[collect]\nrate = {rate}\n"))


@pytest.mark.parametrize("rate", [1000.0, 0.1, True])
def test_the_daemon_refuses_a_checkpoint_rate_it_cannot_run(tmp_path: Path, capsys, rate: object) -> None:
    model = tmp_path / "rate.pt"
    torch.save({**torch.load(SHIPPED, weights_only=True), "control_rate": rate}, model)
    cfg = _config(tmp_path, f'[daemon]\nmodel = "{model}"\n')
    _refused(
        capsys,
        ["run", "--sim", "--seconds", "1", "--config", str(cfg)],
        str(model),
        "control_rate",
        "1-100 Hz",
        code=EX_DATAERR,
    )


# -- the table: config files -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "named"),
    [
        ('[mic]\nlatency = "bogus"\n', "mic.latency"),
        ("[mic]\nlatency = 5.0\n", "mic.latency"),
        ("[d435]\nqueue_size = 0\n", "d435.queue_size"),
        ("[sound]\nwindow = 0\n", "[sound] window"),
        ("[sound]\nwindow = 255\n", "[sound] window"),
        ("[sound]\nwindow = 600\n", "[sound] window = 600 samples at [mic] sample_rate = 48000 Hz has no FFT bin"),
        ("[sound]\nwindow = 200000\n", "[sound] window = 200000 samples is longer than the mic's ring buffer"),
    ],
)
def test_a_bad_sensor_setting_is_refused_at_load(tmp_path: Path, capsys, text: str, named: str) -> None:
    path = _config(tmp_path, text)
    _refused(capsys, ["run", "--sim", "--seconds", "1", "--config", str(path)], named, str(path))


def test_a_sound_window_long_enough_for_the_band_loads(tmp_path: Path) -> None:
    assert load(_config(tmp_path, "[sound]\nwindow = 1200\n")).sound.window == 1200


def test_a_directory_as_config_is_named(tmp_path: Path, capsys) -> None:
    _refused(capsys, ["run", "--sim", "--seconds", "1", "--config", str(tmp_path)], f"{tmp_path} is a directory")


def test_a_binary_file_as_config_is_named(tmp_path: Path, capsys) -> None:
    path = tmp_path / "dtxd.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    _refused(capsys, ["run", "--sim", "--seconds", "1", "--config", str(path)], str(path), "not a TOML text file")


# -- the table: checkpoints -------------------------------------------------------------------------
def _model(tmp_path: Path, edit) -> Path:
    """The shipped checkpoint with `edit(data)` applied, saved as <tmp>/bad.pt."""
    data = torch.load(SHIPPED, weights_only=True)
    edit(data)
    path = tmp_path / "bad.pt"
    torch.save(data, path)
    return path


def _daemon_refuses(tmp_path: Path, capsys, model: Path, *named: str) -> None:
    cfg = _config(tmp_path, f'[daemon]\nmodel = "{model}"\n')
    _refused(capsys, ["run", "--sim", "--seconds", "1", "--config", str(cfg)], str(model), *named, code=EX_DATAERR)


def test_a_checkpoint_of_only_its_format_names_what_it_lacks(tmp_path: Path, capsys) -> None:
    model = tmp_path / "bare.pt"
    torch.save({"format": "dtxd-dtxnet"}, model)
    _daemon_refuses(tmp_path, capsys, model, "lacks version, model_config")


def test_a_checkpoint_without_a_version_names_it(tmp_path: Path, capsys) -> None:
    _daemon_refuses(tmp_path, capsys, _model(tmp_path, lambda d: d.pop("version")), "lacks version")


@pytest.mark.parametrize("field", ["image_config", "train_config"])
def test_an_unknown_key_in_the_stored_settings_is_named(tmp_path: Path, capsys, field: str) -> None:
    model = _model(tmp_path, lambda d: d[field].update(bogus=1))
    _daemon_refuses(tmp_path, capsys, model, f"{field}.bogus: unknown key")


def test_weights_too_large_to_plan_with_are_refused_naming_the_checkpoint(tmp_path: Path, capsys) -> None:
    def scale(data: dict) -> None:  # finite, so the load passes; the warm-up plan overflows
        data["state_dict"] = {k: v * 1e30 if v.is_floating_point() else v for k, v in data["state_dict"].items()}

    _daemon_refuses(tmp_path, capsys, _model(tmp_path, scale), "first plan is not finite")


# -- the table: datasets ---------------------------------------------------------------------------
def _step(i: int, poison: str | None = None, at: int = 20) -> Step:
    """A babbling step with a hit every 10 steps (enough to calibrate); `poison` is NaN at step `at`."""
    time = np.nan if poison == "time" and i == at else (i + 1) / 15
    shoulder = np.nan if poison == "angle" and i == at else np.sin(0.3 * i)
    return Step(
        time=time,
        angle=np.array([shoulder, np.cos(0.3 * i)]),
        velocity=np.array([0.1, -0.1]),
        torque=np.array([0.05, -0.05]),
        command=np.array([0.1, -0.1]),
        image=np.zeros((64, 64), np.uint8),
        flow=np.zeros((2, 64, 64)),
        o=0.0,
        v=0.1 if i % 10 == 5 else 0.001 * (1 + i % 3),
    )


def _dataset(path: Path, poison: str | None = None, rate: object = 15.0) -> Path:
    writer = DatasetWriter(path, {"seed": 1, "control_rate": rate}, np.zeros((480, 640, 3), np.uint8))
    for i in range(45):
        writer.append(_step(i, poison))
    writer.close()
    return path


CALIBRATED = "[sound]\nv_thre = 0.012\nv_ref = 0.1\n"


@pytest.mark.parametrize("array", ["angle", "time"])
def test_train_refuses_nan_in_a_dataset_naming_the_array_and_the_run(tmp_path: Path, capsys, array: str) -> None:
    run = _dataset(tmp_path / "nan.zarr", poison=array)
    cfg = _config(tmp_path, CALIBRATED)
    argv = ["train", str(run), "--config", str(cfg), "--epochs", "1", "--out", str(tmp_path / "models")]
    _refused(capsys, argv, str(run), f"array '{array}'", "step 20", code=EX_DATAERR)
    assert not (tmp_path / "models" / "dtxnet-3+.pt").exists()


def test_train_refuses_a_dataset_recorded_at_a_rate_it_cannot_run(tmp_path: Path, capsys) -> None:
    run = _dataset(tmp_path / "fast.zarr", rate=1000.0)
    cfg = _config(tmp_path, CALIBRATED)
    _refused(
        capsys,
        ["train", str(run), "--config", str(cfg), "--out", str(tmp_path / "m")],
        str(run),
        "control_rate",
        code=EX_DATAERR,
    )


# -- the table: calibrate --write ------------------------------------------------------------------
def test_calibrate_into_a_file_whose_sound_is_not_a_table_changes_nothing(tmp_path: Path, capsys) -> None:
    run = _dataset(tmp_path / "babble.zarr")
    text = "# my robot\nsound = 1\n"
    target = _config(tmp_path, text)
    _refused(capsys, ["calibrate", str(run), "--write", str(target)], str(target), "sound = 1 is not a table", "v_thre")
    assert target.read_text() == text


def test_calibrate_into_a_file_that_cannot_be_written_names_it(tmp_path: Path, capsys) -> None:
    run = _dataset(tmp_path / "babble.zarr")
    (tmp_path / "afile").write_text("")
    target = tmp_path / "afile" / "dtxd.toml"  # its parent is a file: Not a directory, even for root
    _refused(capsys, ["calibrate", str(run), "--write", str(target)], str(target), "cannot write", "v_ref = ")


@pytest.mark.skipif(ROOT, reason="root writes into a file of mode 0o444 all the same")
def test_calibrate_into_a_read_only_file_names_it(tmp_path: Path, capsys) -> None:
    run = _dataset(tmp_path / "babble.zarr")
    target = _config(tmp_path, "[robot]\n")
    target.chmod(0o444)
    _refused(capsys, ["calibrate", str(run), "--write", str(target)], str(target), "read-only")
    assert target.read_text() == "[robot]\n"


def test_calibrate_still_writes_a_good_file(tmp_path: Path, capsys) -> None:
    run = _dataset(tmp_path / "babble.zarr")
    target = _config(tmp_path, '# mine\n[robot]\nid = "left"\n')
    target.chmod(0o640)
    assert main(["calibrate", str(run), "--write", str(target)]) == 0
    cfg = load(target)
    assert cfg.robot.id == "left" and cfg.sound.calibration() is not None
    assert "# mine" in target.read_text() and target.stat().st_mode & 0o777 == 0o640


# -- the table: command-line arguments -------------------------------------------------------------
def test_eval_refuses_a_negative_time(tmp_path: Path, capsys) -> None:
    _refused(capsys, ["eval", "--minutes", "-1", "--out", str(tmp_path / "eval")], "--minutes", "-1")
    assert not (tmp_path / "eval").exists()


def test_demo_refuses_an_out_folder_it_cannot_write_before_the_swing(tmp_path: Path, capsys) -> None:
    (tmp_path / "afile").write_text("")
    out = tmp_path / "afile" / "demo"  # its parent is a file: Not a directory, even for root
    _refused(capsys, ["demo", "--out", str(out)], "--out", str(out), "cannot write there")


@pytest.mark.parametrize("steps", ["0", "-5"])
def test_collect_refuses_fewer_than_one_step(tmp_path: Path, capsys, steps: str) -> None:
    out = tmp_path / "run.zarr"
    _refused(capsys, ["collect", "--sim", "--steps", steps, "--out", str(out)], "--steps must be >= 1")
    assert not out.exists()


def test_dtxd_sim_takes_the_options_of_run(capsys) -> None:
    args = _parser().parse_args(_sim_is_run(["--sim", "--seconds", "5", "--pattern", "random"]))
    assert (args.command, args.sim, args.seconds, args.pattern) == ("run", True, 5.0, "random")
    assert _sim_is_run(["--sim", "collect", "--steps", "3"]) == ["--sim", "collect", "--steps", "3"]
    # Through main: run's --seconds is parsed (and -1 refused by run), not taken for a subcommand.
    _refused(capsys, ["--sim", "--seconds", "-1"], "--seconds must be > 0")


def test_dtxd_sim_seconds_runs_the_daemon_that_long(tmp_path: Path) -> None:
    """The issue's command line, as a process: it runs the twin and stops after its --seconds."""
    listen = f"tcp/127.0.0.1:{free_port()}"
    cfg = _config(tmp_path, f'[zenoh]\nlisten = ["{listen}"]\n[daemon]\nstate_dir = "{tmp_path / "state"}"\n')
    argv = [sys.executable, "-m", "dtxd.cli", "--sim", "--seconds", "1", "--config", str(cfg)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "mode run" in done.stderr and "invalid choice" not in done.stderr


def test_the_subcommands_that_sim_looks_for_are_the_parsers() -> None:
    sub = next(a for a in _parser()._actions if a.dest == "command")
    assert set(sub.choices) == _COMMANDS


# -- the table: [daemon] record --------------------------------------------------------------------
def test_a_record_folder_that_cannot_be_written_stops_the_daemon_before_it_arms(tmp_path: Path, capsys) -> None:
    # Under a regular file: NotADirectoryError. A folder of mode 0o555 would not do: the tests run
    # as root, whose writes chmod does not stop.
    (tmp_path / "afile").write_text("")
    record = tmp_path / "afile" / "runs"
    cfg = _config(tmp_path, f'[daemon]\nrecord = "{record}"\nstate_dir = "{tmp_path / "state"}"\n')
    _refused(capsys, ["run", "--sim", "--seconds", "1", "--config", str(cfg)], "[daemon] record", str(record))
    assert not (tmp_path / "state").exists()  # the daemon was not made: no e-stop latch, no arming


def test_a_record_folder_that_can_be_written_is_made(tmp_path: Path) -> None:
    cfg = load(_config(tmp_path, f'[daemon]\nrecord = "{tmp_path / "runs" / "today"}"\n'))
    check_record(cfg)
    assert (tmp_path / "runs" / "today").is_dir() and not any((tmp_path / "runs" / "today").iterdir())


def test_a_bad_checkpoint_raises_checkpoint_error_not_another(tmp_path: Path) -> None:
    """The checkpoint's own error for the table's checkpoint cases (the fuzz test has the rest)."""
    path = _model(tmp_path, lambda d: d["train_config"].update(bogus=1))
    with pytest.raises(CheckpointError, match=r"train_config\.bogus"):
        Checkpoint(path)
