"""The target timeline, the paper's target generators, and the safety layer."""

from __future__ import annotations

import numpy as np
import pytest

from dtxd.safety import Safety, SafetyConfig
from dtxd.timeline import Constant, Random, Target, Timeline, make_pattern, next_horizon

PERIOD = 1 / 15


def test_the_horizon_puts_each_hit_on_its_nearest_tick() -> None:
    tl = Timeline()
    tl.add(Target(10.0 + 3 * PERIOD + 0.01, 1.5))  # nearest to tick 3
    tl.add(Target(10.0 + 9 * PERIOD, 0.7))  # beyond a horizon of 8
    tl.add(Target(9.0, 2.0))  # in the past
    np.testing.assert_allclose(tl.horizon(10.0, PERIOD, 8), [0, 0, 1.5, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(tl.horizon(10.0 + PERIOD, PERIOD, 8), [0, 1.5, 0, 0, 0, 0, 0, 0.7])


def test_old_hits_are_forgotten_and_pending_ones_listed() -> None:
    tl = Timeline()
    for t in (1.0, 2.0, 3.0):
        tl.add(Target(t, 1.0))
    tl.forget_before(1.5)
    assert [t.time for t in tl.pending(0.0)] == [2.0, 3.0]
    assert [t.time for t in tl.pending(2.5)] == [3.0]


def test_constant_targets_are_1_every_2_seconds() -> None:
    gen = Constant(rate=15.0)
    values = np.array([gen.next(k) for k in range(300)])
    assert np.flatnonzero(values).tolist() == list(range(0, 300, 30))
    assert set(values[values > 0]) == {1.0}


def test_a_pattern_hit_is_decided_t_control_steps_ahead_and_comes_closer() -> None:
    tl, gen = Timeline(), Constant(rate=15.0)
    horizons = [next_horizon(tl, gen, k, 100.0 + k * PERIOD, PERIOD, 8) for k in range(30)]
    # Step 30's hit is decided at tick 22, at the horizon's end, then moves one slot a tick.
    assert not any(h.any() for h in horizons[:22])
    for k in range(22, 30):
        np.testing.assert_allclose(horizons[k], np.eye(8)[29 - k])


def test_random_targets_are_10_percent_of_steps_uniform_on_0_2_and_seeded() -> None:
    a, b = Random(seed=4), Random(seed=4)
    values = np.array([a.next(k) for k in range(20_000)])
    assert values.tolist()[:500] == [b.next(k) for k in range(500)]
    hits = values[values > 0]
    assert len(hits) / len(values) == pytest.approx(0.1, abs=0.01)
    assert hits.min() > 0.0 and hits.max() <= 2.0
    assert hits.mean() == pytest.approx(1.0, abs=0.05)
    assert not np.array_equal(values[:500], [Random(seed=5).next(k) for k in range(500)])


def test_patterns_are_named() -> None:
    assert make_pattern("constant", 15.0).name == "constant"
    with pytest.raises(ValueError, match="constant, random, off"):
        make_pattern("disco", 15.0)


def test_safety_clamps_and_pushes_back_past_the_soft_limits() -> None:
    s = Safety(SafetyConfig())
    inside = np.array([0.0, 0.0])
    np.testing.assert_allclose(s.filter(np.array([0.5, -0.2]), inside), [0.3, -0.2])
    past = np.array([0.7, -1.6])  # shoulder past theta_max, elbow past theta_min
    np.testing.assert_allclose(s.filter(np.array([0.2, -0.3]), past), [-0.1, 0.1])
    np.testing.assert_allclose(s.filter(np.array([-0.3, 0.3]), past), [-0.3, 0.3])  # already inward
    np.testing.assert_allclose(s.filter(np.array([np.nan, 0.1]), inside), [0.0, 0.1])


def test_the_estop_holds_zero_torque_until_cleared() -> None:
    s = Safety()
    s.estopped = True
    np.testing.assert_allclose(s.filter(np.array([0.3, 0.3]), np.zeros(2)), 0.0)
    s.estopped = False
    np.testing.assert_allclose(s.filter(np.array([0.3, 0.3]), np.zeros(2)), 0.3)
