"""The experiment metrics on hand-made sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dtxd.experiments.metrics import match, score
from dtxd.perception.task import onsets, task_loss

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def test_task_loss_weights_target_steps_by_alpha() -> None:
    target = np.array([0, 1.0, 0, 0])
    measured = np.array([0.5, 0.5, 0, 0])
    # (0 - 0.5)^2 + 10 (1 - 0.5)^2 over 4 steps
    assert task_loss(target, measured) == pytest.approx((0.25 + 2.5) / 4)


def test_task_loss_weights_steps_without_a_target_by_quiet() -> None:
    target = np.array([0, 1.0, 0, 0])
    measured = np.array([0.5, 0.5, 0, 0.2])
    # 3 (0 - 0.5)^2 + 10 (1 - 0.5)^2 + 3 (0 - 0.2)^2 over 4 steps; quiet = 1 is the paper's loss
    assert task_loss(target, measured, quiet=3.0) == pytest.approx((0.75 + 2.5 + 0.12) / 4)
    assert task_loss(target, measured, quiet=1.0) == task_loss(target, measured)
    t = task_loss(torch.as_tensor(target), torch.as_tensor(measured), quiet=3.0)
    assert t.item() == pytest.approx((0.75 + 2.5 + 0.12) / 4)


@pytest.mark.parametrize("alpha", [10.0, 3.7])
def test_task_loss_on_tensors_is_the_loss_on_arrays_and_where_alpha_else_1(alpha: float) -> None:
    rng = np.random.default_rng(0)
    target = np.where(rng.random((6, 8)) < 0.3, 2 * rng.random((6, 8)), 0.0).astype(np.float32)
    o = rng.random((6, 8)).astype(np.float32)
    t_target, t_o = torch.as_tensor(target), torch.tensor(o, requires_grad=True)
    per_row = task_loss(t_target[0], t_o, alpha, dim=1)  # one loss per candidate, as the optimiser asks
    where = (torch.where(t_target[0] > 0, alpha, 1.0) * (t_target[0] - t_o) ** 2).mean(dim=1)
    assert torch.equal(per_row, where)
    np.testing.assert_allclose(per_row.detach().numpy(), task_loss(target[0], o, alpha, dim=1), rtol=1e-6)
    total = task_loss(t_target, t_o, alpha)
    assert total.item() == pytest.approx(task_loss(target, o, alpha), rel=1e-6)
    total.backward()
    assert t_o.grad is not None and torch.isfinite(t_o.grad).all()


def test_onsets_are_rises_from_silence() -> None:
    assert onsets(np.array([0.2, 0.1, 0, 0, 1.0, 0.3, 0, 0.5])).tolist() == [0, 4, 7]


def test_onsets_of_a_stream_continue_from_the_tick_before() -> None:
    o = [0.2, 0.1, 0, 0, 1.0, 0.3, 0, 0.5]
    ticks = [k for k, x in enumerate(o) if onsets([x], before=o[k - 1] if k else 0.0).size]
    assert ticks == onsets(np.array(o)).tolist()
    assert onsets([0.1, 0.0], before=0.2).tolist() == []  # the drum still rings from the tick before


def test_matching_is_within_one_step_nearest_first_and_one_to_one() -> None:
    assert match(np.array([10, 20, 30]), np.array([11, 19, 33])) == [(10, 11), (20, 19)]
    assert match(np.array([10, 11]), np.array([11])) == [(11, 11)]


def test_a_run_with_one_on_time_hit_one_late_and_one_extra() -> None:
    target = np.zeros(900)  # 1 min at 15 Hz
    target[[100, 300]] = 1.0
    measured = np.zeros(900)
    measured[[101, 102]] = [0.6, 0.9]  # on time (+1), its loudest window 0.9
    measured[305] = 1.0  # 5 steps late: unmatched
    measured[600] = 0.4  # nobody asked
    s = score(target, measured, rate=15.0)
    assert (s.n_targets, s.n_hits) == (2, 3)
    assert s.precision == pytest.approx(1 / 3) and s.recall == pytest.approx(1 / 2)
    assert s.f1 == pytest.approx(2 * (1 / 3) * (1 / 2) / (1 / 3 + 1 / 2))
    assert s.volume_error == pytest.approx(0.1)
    assert s.unrequested_per_min == pytest.approx(2.0)


def test_no_hits_at_all() -> None:
    s = score(np.array([0, 1.0, 0]), np.zeros(3), rate=15.0)
    assert s.recall == 0 and s.f1 == 0 and math.isnan(s.volume_error)
