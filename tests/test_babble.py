"""The paper's random-torque babbling: bounded steps, clamped torque, push back at the limits."""

from __future__ import annotations

import numpy as np

from dtxd.control.babble import RandomTorque
from dtxd.dtxnet.config import BabbleConfig


def test_steps_are_bounded_and_torque_is_clamped() -> None:
    babble = RandomTorque(BabbleConfig(), np.random.default_rng(0))
    inside = np.zeros(2)
    u = [babble(inside) for _ in range(2000)]
    du = np.diff(np.array([np.zeros(2), *u]), axis=0)
    assert np.abs(du).max() <= 0.1 + 1e-12
    assert np.abs(u).max() <= 0.3 + 1e-12
    assert np.abs(u).max() > 0.29  # the walk does reach the limits
    assert np.abs(du).max() > 0.09


def test_past_a_joint_limit_the_step_is_du_max_towards_the_inside() -> None:
    cfg = BabbleConfig()
    babble = RandomTorque(cfg, np.random.default_rng(0))
    past = np.array([cfg.theta_max[0] + 0.1, cfg.theta_min[1] - 0.1])
    first = babble(past)
    np.testing.assert_allclose(first, [-0.1, 0.1])
    np.testing.assert_allclose(babble(past), [-0.2, 0.2])


def test_same_seed_same_walk() -> None:
    a = RandomTorque(BabbleConfig(), np.random.default_rng(3))
    b = RandomTorque(BabbleConfig(), np.random.default_rng(3))
    for _ in range(50):
        np.testing.assert_array_equal(a(np.zeros(2)), b(np.zeros(2)))
