"""The experiment metrics on hand-made sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dtxd.metrics import control_loss, match, onsets, score


def test_control_loss_weights_target_steps_by_alpha() -> None:
    target = np.array([0, 1.0, 0, 0])
    measured = np.array([0.5, 0.5, 0, 0])
    # (0 - 0.5)^2 + 10 (1 - 0.5)^2 over 4 steps
    assert control_loss(target, measured) == pytest.approx((0.25 + 2.5) / 4)


def test_onsets_are_rises_from_silence() -> None:
    assert onsets(np.array([0.2, 0.1, 0, 0, 1.0, 0.3, 0, 0.5])).tolist() == [0, 4, 7]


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
