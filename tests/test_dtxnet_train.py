"""Training DTXNET on a small twin run: 900 steps of lockstep babbling, the same on every machine.

The real-time run that `dtxd collect --sim` left when it was killed differs from run to run with
the machine's load; a model trained on it beat silence by 10 % on most runs, not all (CI once saw
0.706 against 0.716).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from dtxd.cli import main
from dtxd.config import load
from dtxd.dataset import open_run
from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.checkpoint import Checkpoint, CheckpointError
from dtxd.dtxnet.control import ControlConfig, DTXNetController
from dtxd.dtxnet.data import _clean_starts, split_windows
from dtxd.dtxnet.model import DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, evaluate, train
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import calibrate, task_loss

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

# 60 % trains: the validation part (24 s of babbling) then holds several hits.
CFG = TrainConfig(epochs=5, batch_size=32, seed=0, train_fraction=0.6)


@pytest.fixture(scope="module")
def windows(lockstep_run):
    run = open_run(lockstep_run)
    cal = calibrate(run.arrays["v"])
    return split_windows([run], CFG.T_train, cal, CFG.train_fraction), cal, run


@pytest.fixture(scope="module")
def trained(windows):
    w, _, _ = windows
    return train(DTXNetConfig(type="3+"), w, CFG)


def test_the_split_is_by_time_and_no_window_crosses_it(windows) -> None:
    w, _, run = windows
    split = round(run.n_steps * CFG.train_fraction)
    assert w.train.max() + CFG.T_train < split <= w.val.min()
    # Every start whose window holds no skipped step (an overrun of the collection), and only those.
    t, T = np.asarray(run.arrays["time"]), CFG.T_train
    whole = [s for s in range(split - T) if np.all(np.diff(t[s : s + T + 1]) < 1.5 * np.median(np.diff(t)))]
    assert w.train.tolist() == whole and len(whole) > 0.5 * (split - T)
    np.testing.assert_allclose(w.joints[:split].mean(0), 0.0, atol=1e-4)  # fitted on training rows only


def test_a_window_never_spans_a_skipped_step() -> None:
    time = np.arange(20) / 15.0
    time[12:] += 1 / 15.0  # the step after 11 came two periods late
    clean = _clean_starts(time, 4)
    assert clean.tolist() == [True] * 8 + [False] * 4 + [True] * 4  # starts 8..11 reach across 11 -> 12


@pytest.mark.slow
def test_a_trained_3plus_beats_predicting_silence(windows, trained) -> None:
    w, _, _ = windows
    b = w.batch(w.val)
    silence = float(task_loss(b["target_o"], torch.zeros_like(b["target_o"]), CFG.alpha))
    assert (b["target_o"] > 0).sum() > 5, "the validation part must hold hits"
    assert trained.best_val_L_o < 0.9 * silence


@pytest.mark.slow
def test_selection_keeps_the_epoch_with_the_lowest_validation_L_o(windows, trained) -> None:
    w, _, _ = windows
    val = [r.val.L_o for r in trained.history]
    assert trained.best_val_L_o == min(val) and trained.best_epoch == 1 + int(np.argmin(val))
    assert evaluate(trained.model, w, w.val, CFG).L_o == pytest.approx(trained.best_val_L_o, rel=1e-5)


def test_training_is_deterministic_with_a_seed(windows) -> None:
    w, _, _ = windows
    cfg = dataclasses.replace(CFG, epochs=1)
    a, b = (train(DTXNetConfig(type="1+"), w, cfg).model.state_dict() for _ in range(2))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_a_checkpoint_holds_what_reproduces_it(tmp_path: Path, windows, trained) -> None:
    w, cal, run = windows
    meta = [{"path": str(run.path), "id": run.dataset_id, "steps": run.n_steps}]
    path = tmp_path / "m.pt"
    digest = checkpoint.save(path, trained, CFG, w.normalisation, cal, ImageConfig(), meta)
    assert digest == checkpoint.file_hash(path)
    ck = Checkpoint(path)
    assert ck.type == "3+" and ck.calibration == cal and ck.train_config == CFG
    assert ck.data["datasets"][0]["id"] == run.dataset_id and ck.data["seed"] == 0
    assert ck.data["versions"]["torch"] == torch.__version__
    b = w.batch(w.val[:16])
    with torch.no_grad():
        torch.testing.assert_close(
            ck.model(b["joints"], b["image"], b["u"]).o, trained.model(b["joints"], b["image"], b["u"]).o
        )


@pytest.mark.slow
def test_corrupt_and_mismatched_checkpoints_are_named(tmp_path: Path, windows, trained) -> None:
    w, cal, _ = windows
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        Checkpoint(bad)
    path = tmp_path / "m.pt"
    checkpoint.save(path, trained, CFG, w.normalisation, cal, ImageConfig(), [])
    data = torch.load(path, weights_only=True)
    data["model_config"]["type"] = "1-"
    torch.save(data, path)
    with pytest.raises(CheckpointError, match="do not fit the model"):
        Checkpoint(path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Checkpoint(tmp_path / "missing.pt")


def test_the_controller_sends_u_of_step_1_within_limits_and_improves_on_its_candidates(windows, small_model) -> None:
    w, _, _ = windows  # the session's 3+ is trained on the same run and split
    ck = Checkpoint(small_model)
    ctl = DTXNetController(ck, ControlConfig())
    joints = ck.normalisation.invert(w.joints[100].numpy())
    target = np.array([0, 0, 0, 1.0, 0, 0, 0, 0])
    step = ctl.step(joints, w.image[100].numpy(), target)
    assert step.u_seq.shape == (8, 2) and np.abs(step.u_seq).max() <= 0.3 + 1e-6
    np.testing.assert_array_equal(step.u_send, step.u_seq[1])
    # gamma = 0 keeps the best candidate, so the result is never worse than the constants
    for c in np.linspace(-0.3, 0.3, 4):
        u = torch.full((1, 8, 2), float(c))
        with torch.no_grad():
            o = ck.model.rollout(ck.model.init_state(torch.as_tensor(w.joints[100:101]), w.image[100:101]), u).o[
                0, :, 0
            ]
        assert step.loss <= float(task_loss(torch.as_tensor(target, dtype=torch.float32), o, 10.0)) + 1e-6
    shifted = ctl.step(joints, w.image[100].numpy(), np.roll(target, -1))
    assert shifted.u_seq.shape == (8, 2)


def test_dtxd_calibrate_and_train_from_the_command_line(tmp_path: Path, lockstep_run, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text("[train]\nbatch_size = 64\n")
    assert main(["--config", str(cfg), "calibrate", str(lockstep_run)]) == 0
    assert load(cfg).sound.calibration() is not None
    out = tmp_path / "models"
    assert (
        main(["--config", str(cfg), "train", str(lockstep_run), "--type", "1-", "--epochs", "2", "--out", str(out)])
        == 0
    )
    assert (out / "dtxnet-1-.pt").is_file() and (out / "losses.png").stat().st_size > 10_000
    assert "| 1- |" in (out / "report.md").read_text()
    printed = capsys.readouterr()
    assert "lowest validation L_o" in printed.out
    # off a terminal (pytest's capture is not one) each epoch is a line of the log
    epochs = [line for line in printed.err.splitlines() if line.startswith("train 1- epoch ")]
    assert [line.split(" (")[0] for line in epochs] == ["train 1- epoch 1/2", "train 1- epoch 2/2"]
    assert all("val L_o" in line for line in epochs)


def test_train_without_calibration_says_what_to_do(tmp_path: Path, lockstep_run, capsys) -> None:
    assert main(["train", str(lockstep_run), "--epochs", "1", "--out", str(tmp_path)]) == 78
    assert "dtxd calibrate" in capsys.readouterr().err
