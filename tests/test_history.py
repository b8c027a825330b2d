"""A history for h(0) (beyond the paper): f_init over the last K ticks of s, o and u.

History 1 is the paper's network; a history-K model trains on windows that carry the K ticks
before their start, its checkpoint keeps K, and the controller feeds it the same rows at each
tick as the dataset holds for that tick.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dtxd.cli import main
from dtxd.config import Config
from dtxd.control.controllers import BPTTControl, TickHistory
from dtxd.dataset import open_run
from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.checkpoint import Checkpoint, CheckpointError
from dtxd.dtxnet.control import DTXNetController
from dtxd.dtxnet.data import split_windows
from dtxd.dtxnet.model import DTXNet, DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, predict, train
from dtxd.offline.collect import ControlRun, collect
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import calibrate

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

K = 3
CFG = TrainConfig(epochs=2, batch_size=64, train_fraction=0.6, history=K)
STEPS = 80  # ticks of the recorded control run: ready holds and plans both come in it
SHIPPED_1 = Path(__file__).parents[1] / "models" / "dtxnet-1-.pt"


@pytest.fixture(scope="module")
def run_and_calibration(lockstep_run):
    run = open_run(lockstep_run)
    return run, calibrate(run.arrays["v"])


@pytest.fixture(scope="module")
def history_model(run_and_calibration, tmp_path_factory) -> Path:
    """A 1- of history K trained for two epochs on the session's lockstep run, saved with its rate."""
    run, cal = run_and_calibration
    windows = split_windows([run], CFG.T_train, cal, CFG.train_fraction, history=K)
    result = train(DTXNetConfig(type="1-", history=K), windows, CFG)
    path = tmp_path_factory.mktemp("history") / "dtxnet-1-.pt"
    checkpoint.save(path, result, CFG, windows.normalisation, cal, ImageConfig(), [], control_rate=15.0)
    return path


def test_history_1_is_the_papers_network() -> None:
    """The same parameters as f_init(s(t)) with the paper's sizes, and h(0) from s(t) alone."""
    torch.manual_seed(0)
    model = DTXNet(DTXNetConfig(type="1-")).eval()
    assert model.f_init.in_features == 6
    paper = 6 * 128 + 128 + 2 * 128 + 128 + 4 * (128 * 128 * 2 + 2 * 128) + 128 + 1
    assert sum(p.numel() for p in model.parameters()) == paper
    joints = torch.randn(4, 6)
    by_hand = torch.tanh(joints @ model.f_init.weight.T + model.f_init.bias)
    assert torch.equal(model.init_state(joints, None), by_hand)


def test_a_seeded_model_is_the_same_with_history_left_at_1() -> None:
    torch.manual_seed(0)
    before = DTXNet(DTXNetConfig(type="3+")).eval()
    torch.manual_seed(0)
    explicit = DTXNet(DTXNetConfig(type="3+", history=1)).eval()
    for (name, a), (_, b) in zip(before.state_dict().items(), explicit.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    x = (torch.randn(2, 6), torch.rand(2, 3, 64, 64), torch.randn(2, 8, 2))
    assert torch.equal(before(*x).o, explicit(*x, torch.randn(2, 4, 9)).o)  # history 1 reads no rows


@pytest.mark.parametrize("kind", ["1-", "2-", "3+"])
def test_f_init_reads_the_k_rows(kind: str) -> None:
    model = DTXNet(DTXNetConfig(type=kind, history=4)).eval()
    rows = 4 * (9 if kind[0] != "2" else 3)  # the image-only types see o and u, not the joints
    assert model.f_init.in_features == rows + (256 if kind[0] != "1" else 0)
    history, image, u = torch.randn(2, 4, 9), torch.rand(2, 3, 64, 64), torch.randn(2, 8, 2)
    with torch.no_grad():
        base = model(None, image, u, history).o
        older = history.clone()
        older[:, 0, 6:] += 1.0  # the oldest tick's o and command
        assert not torch.equal(base, model(None, image, u, older).o)
    with pytest.raises(ValueError, match="history 4 needs rows"):
        model(None, image, u)


def test_windows_carry_the_k_ticks_before_their_start(run_and_calibration) -> None:
    run, cal = run_and_calibration
    w1 = split_windows([run], 8, cal, 0.6)
    wk = split_windows([run], 8, cal, 0.6, history=K)
    split = round(run.n_steps * 0.6)
    # Dropped, not padded: the history would reach before the run's start or across the split.
    assert wk.train.min() >= K and wk.val.min() >= split + K
    assert set(wk.train) == {t for t in w1.train if t >= K}
    assert set(wk.val) == {t for t in w1.val if t >= split + K}
    t = int(wk.val[0])
    rows = wk.batch(np.array([t]))["history"][0]
    np.testing.assert_array_equal(rows[:, :6], wk.joints[t - K + 1 : t + 1])
    np.testing.assert_array_equal(rows[:, 6], wk.o[t - K + 1 : t + 1, 0])
    np.testing.assert_array_equal(rows[:, 7:], wk.u[t - K : t])
    np.testing.assert_array_equal(rows[-1, :6], wk.batch(np.array([t]))["joints"][0])
    assert "history" not in w1.batch(np.array([t]))


def test_a_history_k_checkpoint_round_trips(history_model: Path, run_and_calibration) -> None:
    ck = Checkpoint(history_model)
    assert ck.model.config.history == K and ck.train_config.history == K
    run, cal = run_and_calibration
    windows = split_windows([run], CFG.T_train, cal, CFG.train_fraction, history=K)
    b = windows.batch(windows.val[:16])
    again = DTXNet(ck.model.config)
    again.load_state_dict(torch.load(history_model, weights_only=True)["state_dict"])
    with torch.no_grad():
        assert torch.equal(predict(ck.model, b).o, predict(again.eval(), b).o)


def test_an_old_checkpoint_loads_as_history_1(tmp_path: Path) -> None:
    """The shipped checkpoints were saved before the option: neither config holds it."""
    data = torch.load(SHIPPED_1, weights_only=True)
    assert "history" not in data["model_config"] and "history" not in data["train_config"]
    ck = Checkpoint(SHIPPED_1)
    assert ck.model.config.history == 1 and ck.train_config.history == 1
    assert BPTTControl(DTXNetController(ck)).history is None


def test_a_train_config_that_disagrees_with_the_model_is_refused(history_model: Path, tmp_path: Path) -> None:
    data = torch.load(history_model, weights_only=True)
    data["train_config"]["history"] = 1
    torch.save(data, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"train_config\.history = 1 differs from model_config\.history = 3"):
        Checkpoint(tmp_path / "bad.pt")


def _observation(t: float, angle: float, o: float) -> SimpleNamespace:
    """What TickHistory reads of an Observation."""
    return SimpleNamespace(t=t, joints=np.full(6, angle), o=o)


def test_the_tick_history_pads_its_start_and_restarts_after_a_skipped_tick() -> None:
    history = TickHistory(3, 2, period=0.1)
    first = history.push(_observation(0.0, 1.0, 0.5), np.array([0.1, 0.2]))
    np.testing.assert_array_equal(first, np.tile([1.0] * 6 + [0.5, 0.0, 0.0], (3, 1)))  # at rest before
    rows = history.push(_observation(0.1, 2.0, 0.0), np.array([0.3, 0.4]))
    np.testing.assert_array_equal(rows[-1], [2.0] * 6 + [0.0, 0.1, 0.2])  # u(t-1): the command before
    np.testing.assert_array_equal(rows[:2], first[:2])
    late = history.push(_observation(0.4, 3.0, 0.0), np.zeros(2))  # two ticks skipped
    np.testing.assert_array_equal(late, np.tile([3.0] * 6 + [0.0, 0.0, 0.0], (3, 1)))


@pytest.mark.slow
def test_the_controller_builds_the_datasets_window_at_every_tick(
    history_model: Path, monkeypatch, tmp_path: Path
) -> None:
    """In a recorded lockstep control run (ready holds and plans) f_init gets the dataset's rows of each tick."""
    fed: list[np.ndarray] = []
    observe = BPTTControl.observe

    def spy(self, obs, applied):
        rows = observe(self, obs, applied)
        fed.append(rows.copy())
        return rows

    held = []
    hold = BPTTControl.hold

    def hold_spy(self, obs, applied):
        held.append(obs.t)
        hold(self, obs, applied)

    monkeypatch.setattr(BPTTControl, "observe", spy)
    monkeypatch.setattr(BPTTControl, "hold", hold_spy)
    control = ControlRun(history_model)
    path = collect(Config(), tmp_path / "run.zarr", sim=True, steps=STEPS, lockstep=True, control=control)
    run = open_run(path)
    fed = fed[-run.n_steps :]  # a tick before the first camera frame would not be recorded
    assert len(fed) == run.n_steps and 0 < len(held) < len(fed)  # the hold's ticks are in the history too
    ck = Checkpoint(history_model)
    windows = split_windows([run], 8, ck.calibration, 0.5, history=K)
    starts = np.concatenate([windows.train, windows.val])
    assert len(starts) > STEPS - 2 * (8 + K + 1)
    for t in starts:
        dataset = windows.history_rows(torch.tensor([t]))[0].numpy()
        mine = fed[t].copy()
        mine[:, :6] = windows.normalisation.apply(mine[:, :6])
        np.testing.assert_allclose(mine, dataset, rtol=1e-5, atol=1e-5, err_msg=f"tick {t}")


@pytest.mark.slow
def test_dtxd_train_history(tmp_path: Path, lockstep_run, run_and_calibration) -> None:
    _, cal = run_and_calibration
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f"[sound]\nv_thre = {cal.v_thre}\nv_ref = {cal.v_ref}\n[train]\ntrain_fraction = 0.6\n")
    out = tmp_path / "models"
    args = ["--config", str(cfg), "train", str(lockstep_run), "--type", "1-", "--epochs", "2", "--history", "4"]
    assert main([*args, "--out", str(out)]) == 0
    ck = Checkpoint(out / "dtxnet-1-.pt")
    assert ck.model.config.history == 4 and np.isfinite(ck.data["best_val_L_o"])
    losses = [r["val"]["L_o"] for r in ck.data["history"]]
    assert min(losses) < 1.0 and all(np.isfinite(losses))
