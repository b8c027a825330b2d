"""The control optimiser (paper Sec. II-D, steps a-f) on a tiny untrained model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.control import ControlConfig, DTXNetController
from dtxd.dtxnet.data import Normalisation
from dtxd.dtxnet.model import DTXNet, DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, TrainResult
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration, task_loss


@pytest.fixture(scope="module")
def ck(tmp_path_factory) -> Checkpoint:
    torch.manual_seed(0)
    model = DTXNet(DTXNetConfig(type="1-")).eval()
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    norm = Normalisation(np.zeros(6, np.float32), np.ones(6, np.float32))
    result = TrainResult(model=model, best_epoch=0, best_val_L_o=0.0)
    checkpoint.save(path, result, TrainConfig(), norm, SoundCalibration(0.004, 0.08), ImageConfig(), [])
    return Checkpoint(path)


TARGET = np.array([0, 0, 1.0, 0, 0, 0, 0, 0])
JOINTS = np.array([0.1, -0.2, 0.5, 0.0, 0.05, -0.05])


def _rollout(ck: Checkpoint, u: np.ndarray) -> float:
    with torch.no_grad():
        h0 = ck.model.init_state(torch.as_tensor(JOINTS[None], dtype=torch.float32), None)
        o = ck.model.rollout(h0, torch.as_tensor(u[None], dtype=torch.float32)).o[0, :, 0]
    return float(task_loss(torch.as_tensor(TARGET, dtype=torch.float32), o, 10.0))


def test_step_b_the_shifted_sequence_and_n1_minus_1_constants(ck) -> None:
    ctl = DTXNetController(ck, ControlConfig())
    first = ctl.step(JOINTS, None, TARGET)
    assert first.candidates.shape == (5, 8, 2)
    np.testing.assert_allclose(first.candidates[0], 0.0)  # no previous sequence yet
    for c, level in zip(first.candidates[1:], np.linspace(-0.3, 0.3, 4), strict=True):
        np.testing.assert_allclose(c, level, atol=1e-7)  # constant over T and over the motors
    second = ctl.step(JOINTS, None, TARGET)
    shifted = np.concatenate([first.u_seq[1:], first.u_seq[-1:]])  # shift by one, repeat the last
    np.testing.assert_allclose(second.candidates[0], shifted, atol=1e-7)


def test_step_e_one_normalised_gradient_step_per_gamma(ck) -> None:
    step = DTXNetController(ck, ControlConfig()).step(JOINTS, None, TARGET)
    losses = [_rollout(ck, c) for c in step.candidates]
    best = step.candidates[int(np.argmin(losses))]
    np.testing.assert_allclose(step.refined[0], best, atol=1e-6)  # gamma = 0
    moves = [np.linalg.norm(r - best) for r in step.refined]
    gammas = np.linspace(0.0, 0.3, 5)
    for move, gamma, r in zip(moves, gammas, step.refined, strict=True):
        if np.all(np.abs(r) < 0.3 - 1e-6):  # where no clamp bites, |u - u_best| = gamma
            assert move == pytest.approx(gamma, abs=1e-5)
    assert step.loss == pytest.approx(min(_rollout(ck, r) for r in step.refined), rel=1e-5)
    assert step.loss <= min(losses) + 1e-6


def test_step_f_sends_u_of_i_1(ck) -> None:
    step = DTXNetController(ck, ControlConfig()).step(JOINTS, None, TARGET)
    np.testing.assert_array_equal(step.u_send, step.u_seq[1])


def test_the_horizon_can_change_without_retraining(ck) -> None:
    step = DTXNetController(ck, ControlConfig(T_control=12)).step(JOINTS, None, np.zeros(12))
    assert step.u_seq.shape == (12, 2) and step.o_pred.shape == (12,)
    with pytest.raises(ValueError, match="T_control = 12"):
        DTXNetController(ck, ControlConfig(T_control=12)).step(JOINTS, None, TARGET)
