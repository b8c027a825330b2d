"""The XM430's motion profiles: Profile Velocity (112) and Profile Acceleration (108) as trajectories.

Position modes: a Goal Position write starts a profile from the present trajectory state
(velocity override): a step (Profile Velocity 0), a rectangular profile (Profile Acceleration
0), or a trapezoid, which becomes a triangle when the move is too short to reach the profile
velocity. Velocity-based (Drive Mode bit 2 clear): velocity in 0.229 rpm, acceleration in
214.577 rev/min^2, so t1 = 64 Vp / Ap ms and t2 = 64 dPos / Vp ms as in the e-manual.
Time-based (bit 2 set): Profile Velocity is the move's time t3 and Profile Acceleration its
acceleration time t1 (at most t3 / 2), both in ms. Velocity mode ramps Goal Velocity by
Profile Acceleration. Units here: pulses and milliseconds.
"""

from __future__ import annotations

import math

VEL_UNIT = 0.229 * 4096 / 60_000  # pulses/ms per Profile Velocity unit (0.229 rpm), ~1/64
ACC_UNIT = 214.577 * 4096 / 3.6e9  # pulses/ms^2 per Profile Acceleration unit (214.577 rev/min^2)
ACC_VEL_UNIT = 214.577 / 60_000 / 0.229  # velocity units (0.229 rpm) per ms, per acceleration unit
STEP, RECTANGULAR, TRIANGULAR, TRAPEZOIDAL = 0x00, 0x10, 0x20, 0x30  # Moving Status bits 4-5
SUBSTEP_MS = 1.0  # the trajectory is integrated in steps of at most this (the firmware's 1 kHz)


class Profile:
    """A position trajectory toward the goal: position, velocity and acceleration, in pulses and ms."""

    def __init__(self, position: float = 0.0) -> None:
        self.reset(position)

    def reset(self, position: float) -> None:
        """Stand still at `position` (torque just turned on, a mode change)."""
        self.position = float(position)
        self.velocity = 0.0
        self.acceleration = 0.0
        self.goal = float(position)
        self.vmax = 0.0
        self.amax = math.inf
        self.kind = STEP

    @property
    def ongoing(self) -> bool:
        return self.position != self.goal or self.velocity != 0.0

    def start(self, goal: float, profile_velocity: int, profile_acceleration: int, time_based: bool) -> None:
        """A Goal Position write: plan the profile from where the trajectory is now."""
        self.goal = float(goal)
        distance = abs(self.goal - self.position)
        if time_based:
            t3 = float(profile_velocity)
            t1 = min(float(profile_acceleration), t3 / 2.0)
            if t3 <= 0.0:
                self.kind = STEP
            elif t1 <= 0.0:
                self.kind, self.vmax, self.amax = RECTANGULAR, distance / t3, math.inf
            else:
                self.vmax = distance / (t3 - t1)
                self.amax = self.vmax / t1
                self.kind = TRIANGULAR if 2.0 * t1 >= t3 else TRAPEZOIDAL
            return
        if profile_velocity == 0:
            self.kind = STEP
            return
        self.vmax = profile_velocity * VEL_UNIT
        if profile_acceleration == 0:
            self.kind, self.amax = RECTANGULAR, math.inf
            return
        self.amax = profile_acceleration * ACC_UNIT
        t1 = self.vmax / self.amax  # acceleration time
        t2 = distance / self.vmax  # time at which deceleration starts
        self.kind = TRIANGULAR if t2 < t1 else TRAPEZOIDAL

    def step(self, dt_ms: float) -> None:
        """Advance the trajectory by dt_ms milliseconds."""
        if self.kind == STEP:
            self.position, self.velocity, self.acceleration = self.goal, 0.0, 0.0
            return
        n = max(1, math.ceil(dt_ms / SUBSTEP_MS))
        v0 = self.velocity
        for _ in range(n):
            self._substep(dt_ms / n)
        self.acceleration = (self.velocity - v0) / dt_ms

    def _substep(self, dt: float) -> None:
        d = self.goal - self.position
        if d == 0.0 and self.velocity == 0.0:
            return
        direction = math.copysign(1.0, d) if d else -math.copysign(1.0, self.velocity)
        if math.isinf(self.amax):  # rectangular: the profile velocity at once
            if abs(d) <= self.vmax * dt:
                self.position, self.velocity = self.goal, 0.0
            else:
                self.velocity = direction * self.vmax
                self.position += self.velocity * dt
            return
        v, a = self.velocity, self.amax
        if v * direction > 0.0 and v * v >= 2.0 * a * abs(d):
            # Time to brake: decelerate (at the profile's rate, once it is reached) so as to
            # stop exactly on the goal, as the planned trapezoid does.
            v_new = v - direction * v * v / (2.0 * abs(d)) * dt
            if v_new * direction <= 0.0:
                self.position, self.velocity = self.goal, 0.0
                return
        else:
            # Moving away from the goal: toward standstill; else toward the profile velocity.
            target = 0.0 if v * direction < 0.0 else direction * self.vmax
            v_new = v + max(-a * dt, min(a * dt, target - v))
        self.position += 0.5 * (v + v_new) * dt
        self.velocity = v_new
        if (self.goal - self.position) * direction <= 0.0 and v * direction >= 0.0:
            self.position, self.velocity = self.goal, 0.0  # a move too short for one step


class VelocityRamp:
    """Velocity mode's desired velocity: Goal Velocity reached at Profile Acceleration (0: at once)."""

    def __init__(self) -> None:
        self.value = 0.0  # 0.229 rpm units
        self.goal = 0.0
        self.rate = math.inf  # units per ms

    def start(self, goal: int, profile_acceleration: int, time_based: bool) -> None:
        """A new Goal Velocity (or a new acceleration): plan the ramp from the present value."""
        self.goal = float(goal)
        if profile_acceleration == 0:
            self.rate = math.inf
        elif time_based:
            self.rate = abs(self.goal - self.value) / profile_acceleration or math.inf
        else:
            self.rate = profile_acceleration * ACC_VEL_UNIT

    def step(self, dt_ms: float) -> None:
        gap = self.goal - self.value
        self.value = self.goal if abs(gap) <= self.rate * dt_ms else self.value + math.copysign(self.rate * dt_ms, gap)

    @property
    def ongoing(self) -> bool:
        return self.value != self.goal
