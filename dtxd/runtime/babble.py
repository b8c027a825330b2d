"""The paper's random-torque babbling (Sec. II-C): a bounded random walk of the joint torques."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BabbleConfig:
    """Parameters of the random walk, defaults from the paper (Sec. III-B)."""

    du_max: float = 0.1  # N m, largest change per step
    u_min: float = -0.3  # N m
    u_max: float = 0.3  # N m
    theta_min: tuple[float, float] = (-1.2, -1.5)  # rad, shoulder and elbow soft limits
    theta_max: tuple[float, float] = (0.6, 1.5)  # rad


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
