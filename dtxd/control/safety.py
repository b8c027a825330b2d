"""The safety layer below the optimiser: torque ceiling, velocity-aware soft limits, e-stop."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtxd.drivers.xm430 import TORQUE_CEILING
from dtxd.dtxnet.config import PHYSICAL_MAX, PHYSICAL_MIN, soft_limits_problem

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SafetyConfig:
    """Limits every command passes through, whatever computed it."""

    torque_limit: float = 0.3  # N m, each motor (at most TORQUE_CEILING)
    theta_min: tuple[float, ...] = (-1.2, -1.5)  # rad, soft joint limits
    theta_max: tuple[float, ...] = (0.6, 1.5)  # rad
    push_back: float = 0.1  # N m towards the inside past a soft limit (the collection's du_max)
    brake_decel: float = 5.0  # rad/s^2 the arm is assumed to stop at, braked at full torque (a margin: it stops faster)
    brake_lead: float = 1.0  # control periods before a brake command takes effect
    brake: bool = True  # the velocity-aware brake; collection turns it off to babble as the paper does
    brake_zone: float = 0.3  # rad inside a soft limit: no torque towards it, and the angle moved also brakes
    whip_speed: float = 3.0  # rad/s: while one joint brakes, the others are braked above this speed
    whip_reach: float = 0.6  # rad: ... while that joint is this near the limit it heads for
    period: float = 1.0 / 15.0  # s, the control period
    safe_torque: float = 0.0  # N m held in safe mode (stale sensors)
    # rad: the joints' physical range, wider than the soft limits (dtxd.dtxnet.config: the hard
    # stops plus 0.2 rad for their give; the soft limits lie SOFT_MARGIN inside it). No joint of
    # the arm can read outside it: an angle there is a wrong [xm430] zero_position, a servo's
    # Homing Offset or an encoder fault, and the task stops the arm (zero torque, mode error)
    # while any joint reads there.
    physical_min: tuple[float, ...] = PHYSICAL_MIN
    physical_max: tuple[float, ...] = PHYSICAL_MAX

    def __post_init__(self) -> None:
        if not 0 < self.torque_limit <= TORQUE_CEILING:
            raise ValueError(f"torque_limit must be in (0, {TORQUE_CEILING}] N m, got {self.torque_limit}")
        if abs(self.safe_torque) > self.torque_limit:
            raise ValueError(f"safe_torque {self.safe_torque} exceeds torque_limit {self.torque_limit}")
        lo, hi = self.physical_min, self.physical_max
        if len(lo) != len(hi) or not all(a < b for a, b in zip(lo, hi, strict=True)):  # also refuses nan
            raise ValueError(f"physical_min {lo} must be below physical_max {hi}, one angle per joint")
        if problem := soft_limits_problem(self.theta_min, self.theta_max, "safety", (lo, hi)):
            raise ValueError(problem)

    @classmethod
    def of(cls, cfg) -> SafetyConfig:
        """The limits of a whole dtxd `Config`: the servos' torque limit, the babbling's soft limits."""
        return cls(
            torque_limit=cfg.xm430.torque_limit,
            theta_min=cfg.babble.theta_min,
            theta_max=cfg.babble.theta_max,
            period=1.0 / cfg.collect.rate,
        )


class EstopLatch:
    """The e-stop, kept in a file so that it survives a crash and a restart; None: memory only.

    The arm is never released in memory before the file says so (issue 23, item 1):
    - engaging engages in memory at once (the arm stops at the next tick, however slow the disk),
      then writes the file; if that fails the e-stop stays engaged and OSError is raised, so that
      the caller says it is not persisted;
    - clearing writes the file first and clears only once it is on disk; if that fails OSError is
      raised and the e-stop stays engaged;
    - a file that cannot be read (unreadable, malformed, or on a path that cannot be looked at,
      such as one under a regular file) counts as engaged: it must not release the arm.
    `error` says why the file is not the truth now ('' when it is, or without a file).
    """

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self.error = ""
        self._engaged = self._read(path) if path is not None else False

    def _read(self, path: Path) -> bool:
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:  # never engaged here: the state directory may not exist yet
            return False
        except (OSError, ValueError) as exc:
            return self._unreadable(path, exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc))
        if not isinstance(doc, dict) or not isinstance(doc.get("estop"), bool):
            return self._unreadable(path, 'no "estop": true or false in it')
        return doc["estop"]

    def _unreadable(self, path: Path, why: str) -> bool:
        self.error = f"{path} is unreadable: {why}"
        log.error("e-stop file %s: holding the e-stop engaged", self.error)
        return True

    @property
    def engaged(self) -> bool:
        return self._engaged

    def set(self, engaged: bool) -> None:
        """Engage or clear, as the class says; OSError when the file could not be written."""
        if engaged:
            self._engaged = True
        if self.path is None:
            self._engaged = engaged
            return
        try:
            self._write(engaged)
        except OSError as exc:
            self.error = f"{self.path}: {exc.strerror or exc}"
            raise
        self._engaged, self.error = engaged, ""

    def _write(self, engaged: bool) -> None:
        """The file, atomically: a temporary beside it, synced, then renamed over it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        try:
            with tmp.open("w") as f:
                json.dump({"estop": engaged, "time": time.time()}, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except OSError:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            raise


class Safety:
    """Clamps commands, brakes before the soft limits, pushes back past them, holds the e-stop."""

    def __init__(self, config: SafetyConfig | None = None, latch: EstopLatch | None = None) -> None:
        self.config = config or SafetyConfig()
        self.latch = latch or EstopLatch()
        self.clamped = 0  # commands that needed clamping, a brake or a push back
        self.braked = 0  # commands replaced by a brake

    @property
    def estopped(self) -> bool:
        return self.latch.engaged

    @estopped.setter
    def estopped(self, engaged: bool) -> None:
        self.latch.set(engaged)

    def filter(
        self, u: np.ndarray, angle: np.ndarray, velocity: np.ndarray, angle_before: np.ndarray | None = None
    ) -> np.ndarray:
        """The command to send for the optimiser's `u` at these joint angles (rad) and velocities (rad/s).

        `angle_before` holds the angles one control period earlier (None: not read). Issue 10 has
        the measurements behind the brake's rules.
        """
        c = self.config
        if self.estopped:
            return np.zeros_like(u)
        out = np.clip(np.nan_to_num(np.asarray(u, dtype=float), nan=0.0), -c.torque_limit, c.torque_limit)
        lo, hi = np.asarray(c.theta_min), np.asarray(c.theta_max)
        if c.brake:
            out = self._brake(out, np.asarray(angle, dtype=float), velocity, angle_before, lo, hi)
        # Past a soft limit the command must point back inside, at least push_back strong.
        out = np.where(angle > hi, np.minimum(out, -c.push_back), out)
        out = np.where(angle < lo, np.maximum(out, c.push_back), out)
        if not np.array_equal(out, u):
            self.clamped += 1
        return out

    def _brake(self, out, angle, velocity, angle_before, lo, hi) -> np.ndarray:
        """The velocity-aware part: brake a joint that could not stop inside its limit, and never push at a near one."""
        c = self.config
        omega = np.nan_to_num(np.asarray(velocity, dtype=float))
        toward = self._heading_past(angle, omega, lo, hi)
        near = (angle > hi - c.brake_zone) | (angle < lo + c.brake_zone)
        if angle_before is not None:
            # The flexible links make one reading swing in sign or fall short mid-swing (a shoulder
            # at -2.9 rad/s read as -0.08), so near a limit the angle moved per period counts too.
            # Not further in: there it would brake strikes that stop well short of the limit.
            moved = (angle - np.asarray(angle_before, dtype=float)) / c.period
            toward = np.where(toward != 0, toward, self._heading_past(angle, np.where(near, moved, 0.0), lo, hi))
        if toward.any():
            # A joint heading for its limit gets full torque away from it. The others are braked
            # when fast (a swinging elbow drags the shoulder past its limit against the shoulder's
            # full torque), else left unpowered: the links make slow velocity readings swing in
            # sign, and braking on them would shake the arm towards its limits. Only near that
            # limit: an elbow bouncing off the drum head is braked 1.6 rad from its own, and full
            # torque on the shoulder too swung the stick back onto the head.
            room = np.where(toward > 0, hi - angle, angle - lo)
            whipped = np.any((toward != 0) & (room < c.whip_reach))
            whip = np.where(whipped & (np.abs(omega) > c.whip_speed), -np.sign(omega), 0.0)
            out = np.where(toward != 0, -toward, whip) * c.torque_limit
            self.braked += 1
        # Near a limit no torque towards it: from rest, the motor side covers 0.26 rad in one period
        # at full torque, faster than any velocity shows.
        out = np.where(angle > hi - c.brake_zone, np.minimum(out, 0.0), out)
        return np.where(angle < lo + c.brake_zone, np.maximum(out, 0.0), out)

    def _heading_past(self, angle: np.ndarray, velocity: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Per joint: +1 (-1) if, braked from the next period on, it would stop past its upper (lower) limit."""
        c, omega = self.config, velocity
        stop = angle + omega * c.brake_lead * c.period + omega * np.abs(omega) / (2 * c.brake_decel)
        return np.where((stop > hi) & (omega > 0), 1, 0) - np.where((stop < lo) & (omega < 0), 1, 0)

    def outside_range(self, angle: np.ndarray) -> tuple[int, ...]:
        """The joints (from 0) whose measured angle is outside their physical range: not the arm's."""
        c = self.config
        # Not strict: a joint beyond the configured ranges (a third servo on the bus) has none to check.
        limits = zip(np.asarray(angle, dtype=float), c.physical_min, c.physical_max, strict=False)
        return tuple(i for i, (a, lo, hi) in enumerate(limits) if not lo <= a <= hi)  # nan is outside too

    def describe_range(self, angle: np.ndarray, joints: tuple[int, ...]) -> str:
        """The `joints` outside their physical range, with what they read."""
        c = self.config
        return "; ".join(
            f"joint {i + 1} reads {float(angle[i]):.2f} rad, outside [{c.physical_min[i]:g}, {c.physical_max[i]:g}]"
            for i in joints
        )

    def safe_command(self, motors: int) -> np.ndarray:
        """What safe mode holds: the configured torque (zero by default)."""
        return np.full(motors, 0.0 if self.estopped else self.config.safe_torque)


def excursion(angle: np.ndarray, config: SafetyConfig) -> float:
    """How far (rad) the furthest joint is past its soft limit; 0 inside."""
    past = np.maximum(np.asarray(angle) - config.theta_max, np.asarray(config.theta_min) - np.asarray(angle))
    return max(0.0, float(np.max(past))) if np.all(np.isfinite(past)) else math.inf
