"""The safety layer below the optimiser: torque clamp, soft joint limits and the e-stop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SafetyConfig:
    """Limits every command passes through, whatever computed it."""

    torque_limit: float = 0.3  # N m, each motor
    theta_min: tuple[float, ...] = (-1.2, -1.5)  # rad, soft joint limits
    theta_max: tuple[float, ...] = (0.6, 1.5)  # rad
    push_back: float = 0.1  # N m towards the inside past a soft limit (the collection's du_max)
    safe_torque: float = 0.0  # N m held in safe mode (stale sensors)

    @classmethod
    def of(cls, cfg) -> SafetyConfig:
        """The limits of a whole dtxd `Config`: the servos' torque limit, the babbling's soft limits."""
        return cls(torque_limit=cfg.xm430.torque_limit, theta_min=cfg.babble.theta_min, theta_max=cfg.babble.theta_max)


class Safety:
    """Clamps commands, pushes back past the soft limits, and holds the e-stop."""

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config or SafetyConfig()
        self.estopped = False
        self.clamped = 0  # commands that needed clamping or a push back

    def filter(self, u: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """The command to send for the optimiser's `u` at these joint angles (N m)."""
        c = self.config
        if self.estopped:
            return np.zeros_like(u)
        out = np.clip(np.nan_to_num(np.asarray(u, dtype=float), nan=0.0), -c.torque_limit, c.torque_limit)
        lo, hi = np.asarray(c.theta_min), np.asarray(c.theta_max)
        # Past a soft limit the command must point back inside, at least push_back strong.
        out = np.where(angle > hi, np.minimum(out, -c.push_back), out)
        out = np.where(angle < lo, np.maximum(out, c.push_back), out)
        if not np.array_equal(out, u):
            self.clamped += 1
        return out

    def safe_command(self, motors: int) -> np.ndarray:
        """What safe mode holds: the configured torque (zero by default)."""
        return np.full(motors, 0.0 if self.estopped else self.config.safe_torque)
