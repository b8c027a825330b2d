"""The target timeline, the paper's target generators, and the safety layer."""

from __future__ import annotations

import numpy as np
import pytest

from dtxd.control.safety import EstopLatch, Safety, SafetyConfig, excursion
from dtxd.control.timeline import (
    MAX_PENDING,
    Constant,
    Random,
    Target,
    Timeline,
    TimelineFull,
    make_pattern,
    next_horizon,
)
from dtxd.drivers.xm430 import TORQUE_CEILING

PERIOD = 1 / 15


def test_the_horizon_puts_each_hit_on_its_nearest_tick() -> None:
    tl = Timeline()
    tl.schedule([Target(10.0 + 3 * PERIOD + 0.01, 1.5)])  # nearest to tick 3
    tl.schedule([Target(10.0 + 9 * PERIOD, 0.7)])  # beyond a horizon of 8
    tl.schedule([Target(9.0, 2.0)])  # in the past
    np.testing.assert_allclose(tl.horizon(10.0, PERIOD, 8), [0, 0, 1.5, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(tl.horizon(10.0 + PERIOD, PERIOD, 8), [0, 1.5, 0, 0, 0, 0, 0, 0.7])


def test_old_hits_are_forgotten_and_pending_ones_listed() -> None:
    tl = Timeline()
    for t in (1.0, 2.0, 3.0):
        tl.schedule([Target(t, 1.0)])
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
    inside, still = np.array([0.0, 0.0]), np.zeros(2)
    np.testing.assert_allclose(s.filter(np.array([0.5, -0.2]), inside, still), [0.3, -0.2])
    past = np.array([0.7, -1.6])  # shoulder past theta_max, elbow past theta_min
    np.testing.assert_allclose(s.filter(np.array([0.2, -0.3]), past, still), [-0.1, 0.1])
    np.testing.assert_allclose(s.filter(np.array([-0.3, 0.3]), past, still), [-0.3, 0.3])  # already inward
    np.testing.assert_allclose(s.filter(np.array([np.nan, 0.1]), inside, still), [0.0, 0.1])


def test_a_fast_arm_is_braked_before_its_soft_limit_and_a_slow_one_is_not() -> None:
    s = Safety(SafetyConfig())
    near = np.array([0.3, 0.0])  # 0.3 rad inside the shoulder's upper limit
    np.testing.assert_allclose(s.filter(np.array([0.2, 0.1]), near, np.array([0.5, 0.0])), [0.2, 0.1])
    # At 4 rad/s it cannot stop in 0.3 rad: full torque away from the limit, and none on the other joint.
    np.testing.assert_allclose(s.filter(np.array([0.2, 0.1]), near, np.array([4.0, -1.0])), [-0.3, 0.0])
    np.testing.assert_allclose(s.filter(np.array([0.2, 0.1]), near, np.array([4.0, -5.0])), [-0.3, 0.3])
    assert s.braked == 2
    # Heading away from the limit is never braked.
    np.testing.assert_allclose(s.filter(np.array([0.2, 0.1]), near, np.array([-1.0, 0.0])), [0.2, 0.1])


def test_an_elbow_braked_far_from_its_limit_leaves_the_shoulder_unpowered() -> None:
    # The elbow as at tick 31 of a lockstep Constant run (seed 0): bouncing off the drum head at
    # -4.78 rad/s, 1.6 rad from its lower limit, and braked. The shoulder here swings at -3.2 rad/s
    # (above whip_speed) but could stop inside its own limits: in real time, full torque on both
    # swung the stick back onto the head.
    s = Safety(SafetyConfig())
    velocity = np.array([-3.2, -4.78])
    np.testing.assert_allclose(s.filter(np.array([0.1, 0.1]), np.array([0.2, 0.095]), velocity), [0.0, 0.3])
    # Within whip_reach (0.6 rad) of that limit the shoulder is braked as well.
    np.testing.assert_allclose(s.filter(np.array([0.1, 0.1]), np.array([0.2, -0.95]), velocity), [0.3, 0.3])
    assert s.braked == 2


def test_near_a_soft_limit_a_swing_whose_velocity_reads_slow_is_braked_from_how_far_it_moved() -> None:
    # Ticks 4764-4765 of a lockstep Random run (seed 0) that went 0.37 rad past the shoulder's
    # limit: the shoulder moved 0.2 rad in a period (-2.9 rad/s), the link's swing read -0.08 rad/s.
    s = Safety(SafetyConfig())
    angle, velocity, before = np.array([-1.153, -0.979]), np.array([-0.08, 2.07]), np.array([-0.957, -0.944])
    u = np.array([-0.3, -0.3])
    np.testing.assert_allclose(s.filter(u, angle, velocity), [0.0, -0.3])  # the reading alone: no brake
    np.testing.assert_allclose(s.filter(u, angle, velocity, before), [0.3, 0.0])  # full torque back
    assert s.braked == 1
    # Tick 1052 of seed 1: creeping at -1.07 rad/s per the angles, read as +1.39 (away from the limit).
    angle, velocity, before = np.array([-1.153, -0.769]), np.array([1.39, 2.38]), np.array([-1.082, -0.767])
    np.testing.assert_allclose(s.filter(u, angle, velocity, before), [0.3, 0.0])
    assert s.braked == 2
    # Further in, a strike towards the shoulder's upper limit goes by the reading, 2.0 rad/s, and
    # stops short of the limit; on the 2.2 rad/s it moved it would have been braked mid-swing.
    angle, velocity, before = np.array([0.01, -0.3]), np.array([2.0, 0.0]), np.array([0.01 - 2.2 / 15, -0.3])
    np.testing.assert_allclose(s.filter(np.array([0.06, 0.0]), angle, velocity, before), [0.06, 0.0])
    assert s.braked == 2


def test_near_a_soft_limit_no_torque_pushes_towards_it() -> None:
    s = Safety(SafetyConfig())  # brake_zone 0.3 rad: the shoulder's upper limit is 0.6
    still = np.zeros(2)
    np.testing.assert_allclose(s.filter(np.array([0.2, 0.1]), np.array([0.45, 0.0]), still), [0.0, 0.1])
    np.testing.assert_allclose(s.filter(np.array([-0.2, 0.1]), np.array([0.45, 0.0]), still), [-0.2, 0.1])
    np.testing.assert_allclose(s.filter(np.array([0.2, 0.1]), np.array([0.25, 0.0]), still), [0.2, 0.1])
    off = Safety(SafetyConfig(brake=False))  # collection babbles as the paper does, right up to the limit
    np.testing.assert_allclose(off.filter(np.array([0.2, 0.1]), np.array([0.45, 0.0]), still), [0.2, 0.1])


def test_the_brake_keeps_full_torque_pushes_within_a_tenth_of_a_radian_of_the_soft_limits(world) -> None:
    # The worst case for the brake: full torque, in random directions held 1.3 s each, for 60 s.
    cfg, rng = SafetyConfig(), np.random.default_rng(0)
    s, worst, before = Safety(cfg), 0.0, None
    for k in range(900):
        if k % 20 == 0:
            u = rng.choice([-0.3, 0.3], 2)
        js = world.joint_state()
        worst = max(worst, excursion(js.angle, cfg))
        world.step(s.filter(u, js.angle, js.velocity, before))
        before = js.angle
    assert worst <= 0.1
    assert s.braked > 0


def test_no_configuration_commands_more_than_the_hard_ceiling() -> None:
    with pytest.raises(ValueError, match="torque_limit"):
        SafetyConfig(torque_limit=TORQUE_CEILING * 1.5)
    with pytest.raises(ValueError, match="torque_limit"):
        SafetyConfig(torque_limit=float("nan"))


def test_the_estop_holds_zero_torque_until_cleared() -> None:
    s = Safety()
    s.estopped = True
    np.testing.assert_allclose(s.filter(np.array([0.3, 0.3]), np.zeros(2), np.zeros(2)), 0.0)
    s.estopped = False
    np.testing.assert_allclose(s.filter(np.array([0.3, 0.3]), np.zeros(2), np.zeros(2)), 0.3)


def test_the_estop_survives_a_new_latch_on_its_file_and_only_a_clear_releases_it(tmp_path) -> None:
    path = tmp_path / "state" / "estop-sim.json"
    EstopLatch(path).set(True)
    assert EstopLatch(path).engaged  # a restarted daemon reads it back
    EstopLatch(path).set(False)
    assert not EstopLatch(path).engaged
    path.write_text("{garbage")
    assert EstopLatch(path).engaged  # unreadable: held engaged, never released by accident


def test_a_full_schedule_refuses_a_whole_batch_and_the_pattern_still_adds_its_hits() -> None:
    tl, gen = Timeline(), Constant(rate=15.0)
    tl.schedule([Target(1000.0 + i, 1.0) for i in range(MAX_PENDING - 10)])
    with pytest.raises(TimelineFull, match="nothing of this command was scheduled"):
        tl.schedule([Target(50.0 + i, 1.0) for i in range(64)])
    assert len(tl.pending(0.0)) == MAX_PENDING - 10  # all or nothing
    tl.schedule([Target(60.0 + i, 1.0) for i in range(10)])
    horizons = [next_horizon(tl, gen, k, 100.0 + k * PERIOD, PERIOD, 8) for k in range(30)]
    assert horizons[29][0] == 1.0  # the pattern's hit at step 30, scheduled into a full timeline
