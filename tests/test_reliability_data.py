"""Issue 10, items 9-11: NaN never reaches a command, damaged datasets are named, collect stops cleanly.

9.  A checkpoint with non-finite weights is refused at load; a period whose input, prediction
    or loss is not finite raises NonFiniteError instead of returning a NaN command.
10. A run with a missing or undecodable chunk, or a garbage zarr.json, is refused by `open_run`
    naming the array and the steps (or the file); `dtxd train` then exits 2.
11. `dtxd collect` on SIGTERM or SIGINT flushes and closes the dataset with its counters, turns
    torque off, closes the twins (the microphone's temporary directory goes) and exits 0.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dtxd.cli import main
from dtxd.dataset import DatasetError, DatasetWriter, Step, open_run, raw_frames
from dtxd.dtxnet import checkpoint, control
from dtxd.dtxnet.checkpoint import Checkpoint, CheckpointError
from dtxd.dtxnet.control import ControlConfig, DTXNetController
from dtxd.dtxnet.data import Normalisation
from dtxd.dtxnet.model import DTXNet, DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, TrainResult
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from tests.support.loopback import wait_for

REPO = Path(__file__).resolve().parents[1]
TARGET = np.array([0, 0, 1.0, 0, 0, 0, 0, 0])
JOINTS = np.array([0.1, -0.2, 0.5, 0.0, 0.05, -0.05])


# -- 9: NaN goes through -------------------------------------------------------------------------
def _checkpoint(path: Path, poison=None) -> Path:
    """A real checkpoint file of a tiny untrained 1- DTXNET; `poison(model)` edits its weights first."""
    torch.manual_seed(0)
    model = DTXNet(DTXNetConfig(type="1-")).eval()
    if poison is not None:
        with torch.no_grad():
            poison(model)
    norm = Normalisation(np.zeros(6, np.float32), np.ones(6, np.float32))
    result = TrainResult(model=model, best_epoch=0, best_val_L_o=0.0)
    checkpoint.save(path, result, TrainConfig(), norm, SoundCalibration(0.004, 0.08), ImageConfig(), [])
    return path


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_checkpoint_with_non_finite_weights_is_refused_at_load(tmp_path: Path, bad: float) -> None:
    def poison(model: DTXNet) -> None:
        model.f_update.weight_hh[5, 7] = bad

    path = _checkpoint(tmp_path / "bad.pt", poison)
    with pytest.raises(CheckpointError) as err:
        Checkpoint(path)
    assert str(path) in str(err.value) and "f_update.weight_hh" in str(err.value)
    assert "non-finite" in str(err.value)


def test_a_finite_checkpoint_still_loads_and_steps(tmp_path: Path) -> None:
    ck = Checkpoint(_checkpoint(tmp_path / "good.pt"))
    step = DTXNetController(ck).step(JOINTS, None, TARGET)
    assert np.isfinite(step.u_send).all() and np.isfinite(step.o_pred).all() and math.isfinite(step.loss)


def test_a_prediction_that_overflows_raises_non_finite_error(tmp_path: Path) -> None:
    def overflow(model: DTXNet) -> None:  # finite weights whose output o overflows float32
        model.f_task.weight.fill_(3e38)

    ck = Checkpoint(_checkpoint(tmp_path / "huge.pt", overflow))  # loads: every weight is finite
    with pytest.raises(control.NonFiniteError, match="prediction"):
        DTXNetController(ck).step(JOINTS, None, TARGET)
    assert issubclass(control.NonFiniteError, RuntimeError)


def test_a_loss_that_overflows_raises_non_finite_error(tmp_path: Path) -> None:
    def far(model: DTXNet) -> None:  # o = 1e20 is finite, (o_target - o)^2 is not in float32
        model.f_task.weight.zero_()
        model.f_task.bias.fill_(1e20)

    ck = Checkpoint(_checkpoint(tmp_path / "far.pt", far))
    with pytest.raises(control.NonFiniteError, match="loss"):
        DTXNetController(ck).step(JOINTS, None, TARGET)


def test_nan_joints_never_become_a_command(tmp_path: Path) -> None:
    ctl = DTXNetController(Checkpoint(_checkpoint(tmp_path / "good.pt")))
    first = ctl.step(JOINTS, None, TARGET)
    bad = JOINTS.copy()
    bad[2] = np.nan
    with pytest.raises(control.NonFiniteError, match="joints"):
        ctl.step(bad, None, TARGET)
    # The failed period left nothing behind: the next one shifts the last good sequence.
    second = ctl.step(JOINTS, None, TARGET)
    np.testing.assert_allclose(second.candidates[0], np.concatenate([first.u_seq[1:], first.u_seq[-1:]]))
    assert np.isfinite(second.u_send).all()


def test_a_nan_target_raises_non_finite_error(tmp_path: Path) -> None:
    ctl = DTXNetController(Checkpoint(_checkpoint(tmp_path / "good.pt")), ControlConfig())
    target = TARGET.copy()
    target[3] = np.nan
    with pytest.raises(control.NonFiniteError, match="target"):
        ctl.step(JOINTS, None, target)


# -- 10: a damaged dataset reads as zeros ----------------------------------------------------------
def _step(i: int) -> Step:
    """A step whose every array is non-zero, so that a chunk read as zeros would be wrong."""
    phase = 0.3 * i
    return Step(
        time=(i + 1) / 15,
        angle=np.array([np.sin(phase), np.cos(phase)]),
        velocity=np.array([np.cos(phase), -np.sin(phase)]),
        torque=np.array([0.1, -0.1]) * (1 + i % 3),
        command=np.array([0.2, -0.2]) * (1 + i % 2),
        image=np.full((64, 64), 1, np.uint8),
        flow=np.full((2, 64, 64), 0.5),
        o=1.0 + i % 2,
        v=0.01 * (i + 1),
    )


def _write(path: Path, steps: int = 45, step=_step) -> Path:
    writer = DatasetWriter(path, {"seed": 1}, np.full((480, 640, 3), 7, np.uint8))
    for i in range(steps):
        writer.append(step(i), raw_frame=np.full((480, 640, 3), i, np.uint8) if i % 10 == 0 else None)
    writer.close()
    return path


def _chunk(path: Path, array: str, index: int) -> Path:
    """The file of chunk `index` along the step axis of `array` (the only one across the others)."""
    files = sorted((path / array / "c" / str(index)).rglob("*"))
    files = [f for f in files if f.is_file()] if files else [path / array / "c" / str(index)]
    assert len(files) == 1 and files[0].is_file(), files
    return files[0]


@pytest.mark.parametrize("array", ["angle", "image", "command", "flow"])
def test_a_deleted_chunk_is_named_with_its_steps(tmp_path: Path, array: str) -> None:
    path = _write(tmp_path / "r.zarr")
    _chunk(path, array, 1).unlink()  # steps 15-29
    with pytest.raises(DatasetError) as err:
        open_run(path)
    assert f"'{array}'" in str(err.value) and "steps 15-29" in str(err.value)


def test_a_deleted_chunk_of_a_per_step_scalar_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path / "r.zarr")
    (path / "o" / "c" / "0").unlink()  # one chunk of 1024 steps holds all 45
    with pytest.raises(DatasetError, match=r"'o' lacks steps 0-44"):
        open_run(path)


def test_a_truncated_chunk_is_named_with_its_steps(tmp_path: Path) -> None:
    path = _write(tmp_path / "r.zarr")
    chunk = _chunk(path, "velocity", 2)
    chunk.write_bytes(chunk.read_bytes()[:-4])
    with pytest.raises(DatasetError, match=r"'velocity' cannot be read at steps 30-44"):
        open_run(path)


def test_a_flipped_byte_in_a_chunk_is_detected(tmp_path: Path) -> None:
    path = _write(tmp_path / "r.zarr")
    chunk = _chunk(path, "angle", 1)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"'angle' cannot be read at steps 15-29"):
        open_run(path)


def test_a_deleted_background_or_raw_frame_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path / "r.zarr")
    _chunk(path, "raw_frames", 2).unlink()
    with pytest.raises(DatasetError, match=r"'raw_frames' lacks frame 2"):
        raw_frames(path)
    next(f for f in (path / "background" / "c").rglob("*") if f.is_file()).unlink()
    with pytest.raises(DatasetError, match=r"'background'"):
        open_run(path)


def test_chunks_that_hold_only_zeros_are_written_and_read_back(tmp_path: Path) -> None:
    """Zarr skips all-fill chunks by default; the writer keeps them, so their absence means damage."""

    def quiet(i: int) -> Step:
        s = _step(i)
        return Step(s.time, s.angle, s.velocity, s.torque, np.zeros(2), np.zeros((64, 64), np.uint8),
                    np.zeros((2, 64, 64)), 0.0, s.v)  # fmt: skip

    path = _write(tmp_path / "r.zarr", step=quiet)
    run = open_run(path)
    assert run.n_steps == 45 and not run.arrays["command"].any() and not run.arrays["o"].any()
    assert _chunk(path, "command", 2).is_file() and (path / "o" / "c" / "0").is_file()


@pytest.mark.parametrize("meta", ["zarr.json", "angle/zarr.json", "time/zarr.json", "background/zarr.json"])
def test_a_garbage_zarr_json_is_named(tmp_path: Path, meta: str) -> None:
    path = _write(tmp_path / "r.zarr")
    (path / meta).write_text('{"zarr_format": 3, "node_type": "arr')
    with pytest.raises(DatasetError) as err:
        open_run(path)
    assert str(path / meta) in str(err.value)


def test_train_exits_65_naming_the_damaged_array(tmp_path: Path, capsys) -> None:
    path = _write(tmp_path / "r.zarr", steps=150)
    _chunk(path, "torque", 4).unlink()  # steps 60-74
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text("[sound]\nv_thre = 0.004\nv_ref = 0.08\n")
    argv = ["--config", str(cfg), "train", str(path), "--type", "1-", "--epochs", "1", "--out", str(tmp_path / "m")]
    assert main(argv) == 65  # EX_DATAERR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'torque'" in err[0] and "steps 60-74" in err[0], err
    assert not (tmp_path / "m" / "dtxnet-1-.pt").exists()


# -- 11: `dtxd collect` on SIGTERM ----------------------------------------------------------------
def _n_steps(path: Path) -> int:
    try:
        return int(json.loads((path / "zarr.json").read_text())["attributes"].get("n_steps", 0))
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_collect_stops_cleanly_on_a_signal(tmp_path: Path, sig: signal.Signals) -> None:
    out, tmp = tmp_path / "babble.zarr", tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(REPO)}  # the mic twin's dir goes here
    cmd = [sys.executable, "-m", "dtxd.cli", "collect", "--sim", "--steps", "4500", "--out", str(out)]
    with (tmp_path / "collect.log").open("w+") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=log, text=True)
        try:
            wait_for(lambda: _n_steps(out) >= 30 or proc.poll() is not None, 45)
            flushed = _n_steps(out)
            assert flushed >= 30 and proc.poll() is None, f"rc {proc.poll()}: {(tmp_path / 'collect.log').read_text()}"
            assert list(tmp.glob("dtxd-mic-*")), "the mic twin's temporary directory should exist while it runs"
            proc.send_signal(sig)
            stdout, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        log.seek(0)
        stderr = log.read()
    assert proc.returncode == 0, f"rc {proc.returncode}: {stderr[-3000:]}"
    assert stdout.strip() == str(out)
    assert "torque off" in stderr and f"{sig.name} received" in stderr, stderr[-3000:]
    run = open_run(out)
    assert flushed <= run.n_steps < 4500
    for counter in ("overruns", "watchdog_expiries", "bus_restarts", "hits"):
        assert isinstance(run.attrs[counter], int), (counter, run.attrs)
    assert not list(tmp.glob("dtxd-mic-*")), "the mic twin's temporary directory was left behind"
