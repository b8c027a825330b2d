"""The paper's random-torque babbling (Sec. II-C): a bounded random walk of the joint torques."""

from __future__ import annotations

import numpy as np

from dtxd.dtxnet.config import BabbleConfig


class RandomTorque:
    """u(t) = clip(u(t-1) + du, u_min, u_max), du ~ U[-du_max, du_max] per motor.

    Past a soft joint limit, du is du_max towards the inside instead (the Japanese text).
    """

    def __init__(self, config: BabbleConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self._u = np.zeros(len(config.theta_min))
        self._lo = np.asarray(config.theta_min, dtype=float)
        self._hi = np.asarray(config.theta_max, dtype=float)

    def __call__(self, angle: np.ndarray) -> np.ndarray:
        """The next torque command (N m) given the measured joint angles (rad)."""
        c = self.config
        du = self._rng.uniform(-c.du_max, c.du_max, self._u.shape)
        du = np.where(angle < self._lo, c.du_max, np.where(angle > self._hi, -c.du_max, du))
        self._u = np.clip(self._u + du, c.u_min, c.u_max)
        return self._u.copy()
