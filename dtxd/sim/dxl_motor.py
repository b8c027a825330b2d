"""The world side of one XM430-W210 twin: its operating modes' controllers, the motor, overload.

`MotorModel` reads a copy of the servo's control table (see `sim.dxl_shared`) and turns it into
the torque of one joint of the world, as the e-manual's block diagrams do:

- 0 current: Goal Current x 2.69 mA x the torque constant;
- 1 velocity: Goal Velocity, ramped by Profile Acceleration, through the velocity PI (76, 78)
  to a PWM;
- 3 position, 4 extended position: Goal Position through the profile and the position PID and
  feedforward (80-90) to a PWM;
- 5 current-based position: the same PID to a desired current, limited by Goal Current, then
  by the voltage Goal PWM allows;
- 16 PWM: Goal PWM straight to the motor.

A PWM (limited by Goal PWM) is a voltage on the motor: torque = stall torque x (duty - speed /
no-load speed). It reports the present state for the servo's table (`sense`), and latches the
overload error: the e-manual gives no figure, so the twin calls a servo overloaded while its
Present Current (the joint's actual torque) is at least 90 % of the stall current with the
shaft stalled (|Present Velocity| at most Moving Threshold), and trips after 5 s of that (a
leaky count: time below it counts back down). Only when Shutdown (63) has bit 5, as by default.

The winding heats with its current: a first-order model, `HEAT_AT_STALL` C above the air at
the stall current held, approached with the time constant `HEAT_TAU`. ROBOTIS publishes no
thermal figures; these make a servo held at its stall current reach the 80 C Temperature Limit
in about nine minutes from 30 C air, while the arm's strikes at 0.3 N m (a tenth of stall) warm
it by under 1 C. The servo's table (`sim.dxl_servo`) adds the heating to the air around it.
"""

from __future__ import annotations

import math

from dtxd.sim.dxl_profile import VEL_UNIT, Profile, VelocityRamp
from dtxd.sim.dxl_shared import PRIVATE, SENSOR
from dtxd.sim.dxl_table import BY_NAME, POSITION_MODES, TABLE_SIZE

TORQUE_CONSTANT = 3.0 / 2.3  # N m/A, the XM430-W210's stall ratio at 12 V
CURRENT_UNIT = 2.69e-3  # A per Goal/Present Current unit
VELOCITY_UNIT = 0.229 * 2.0 * math.pi / 60.0  # rad/s per Present Velocity unit
PULSES_PER_REV = 4096
CENTRE = 2048  # raw position of a joint angle of 0
PWM_FULL = 885
OVERLOAD_BIT = 1 << 5
OVERLOAD_CURRENT = 0.9  # of the stall current
OVERLOAD_SECONDS = 5.0
IN_POSITION_PULSES = 20  # Moving Status In-Position band (the e-manual gives none)
FOLLOWING_ERROR_PULSES = 256  # Moving Status Following Error beyond this from the trajectory
REVERSE, TIME_BASED = 0x01, 0x04  # Drive Mode bits
HEAT_AT_STALL = 60.0  # C above the air, the stall current held for long
HEAT_TAU = 300.0  # s, the winding's thermal time constant


def reg(table: bytes, name: str) -> int:
    """A field's value in a copy of the control table."""
    f = BY_NAME[name]
    return int.from_bytes(table[f.addr : f.addr + f.size], "little", signed=f.signed)


class MotorModel:
    """One servo's controllers, profile and motor, driven by copies of its control table."""

    def __init__(self, stall_torque: float = 3.0, no_load_speed: float = 8.06) -> None:
        self.stall_torque = stall_torque
        self.no_load_speed = no_load_speed
        self.profile = Profile(CENTRE)
        self.ramp = VelocityRamp()
        self._integral = 0.0
        self._goal_writes = -1
        self._mode = -1
        self._on = False
        self._ramp_goal: tuple[int, int] | None = None
        self.raw = CENTRE  # present position, servo frame, without homing or multi-turn offsets
        self.duty = 0.0  # the PWM applied, -1 .. 1
        self.current = 0.0  # A, the joint's torque as the servo's current sensor reads it
        self.overload_s = 0.0
        self.fault_seq = 0
        self.fault_bits = 0
        self._tripped = False
        self.heat = 0.0  # C, the winding above the air around it

    @staticmethod
    def _offset(block: bytes) -> int:
        """Homing offset plus the multi-turn offset: register position = raw + offset."""
        return reg(block, "homing_offset") + PRIVATE.unpack_from(block, TABLE_SIZE)[2]

    def torque(self, block: bytes, velocity: float, dt: float) -> float:
        """The joint torque (N m) this servo applies for the next dt s, from its table copy."""
        table = block[:TABLE_SIZE]
        self._warm(dt)
        if self._tripped and reg(table, "hardware_error_status") & self.fault_bits:
            self._tripped = False  # the servo's table holds the error now (and torque is off)
        on = bool(reg(table, "torque_enable")) and not self._tripped
        mode = reg(table, "operating_mode")
        sign = -1.0 if reg(table, "drive_mode") & REVERSE else 1.0
        v = sign * velocity
        if not on or mode != self._mode or not self._on:
            self._integral = 0.0
            self.profile.reset(self.raw)
            self.ramp = VelocityRamp()
            self._ramp_goal = None
            self._goal_writes = -1 if on else self._goal_writes
        self._on, self._mode = on, mode
        if not on:
            self.duty = 0.0
            return 0.0
        dt_ms = dt * 1000.0
        if mode == 0:
            tau = reg(table, "goal_current") * CURRENT_UNIT * TORQUE_CONSTANT
            self.duty = max(-1.0, min(1.0, tau / self.stall_torque + v / self.no_load_speed))
        elif mode == 1:
            tau = self._velocity_loop(table, v, dt_ms)
        elif mode in POSITION_MODES:
            tau = self._position_loop(block, v, dt_ms, current_based=mode == 5)
        else:  # 16: PWM
            tau = self._voltage(reg(table, "goal_pwm") / PWM_FULL, v)
        return sign * self._overload(table, tau, v, dt)

    def _warm(self, dt: float) -> None:
        """The winding's heating over dt s at the present current (first order, toward I^2 x the stall's)."""
        stall_current = self.stall_torque / TORQUE_CONSTANT
        target = HEAT_AT_STALL * (self.current / stall_current) ** 2
        self.heat += (target - self.heat) * min(1.0, dt / HEAT_TAU)

    def _voltage(self, duty: float, v: float) -> float:
        """A PWM duty as a voltage on the motor: the torque-speed line, no back-EMF compensation."""
        self.duty = duty
        return self.stall_torque * (duty - v / self.no_load_speed)

    def _pwm_limit(self, table: bytes) -> float:
        return min(abs(reg(table, "goal_pwm")), reg(table, "pwm_limit"))

    def _velocity_loop(self, table: bytes, v: float, dt_ms: float) -> float:
        ramp_goal = (reg(table, "goal_velocity"), reg(table, "profile_acceleration"))
        if ramp_goal != self._ramp_goal:
            self._ramp_goal = ramp_goal
            self.ramp.start(*ramp_goal, time_based=bool(reg(table, "drive_mode") & TIME_BASED))
        self.ramp.step(dt_ms)
        error = self.ramp.value - v / VELOCITY_UNIT
        kvp, kvi = reg(table, "velocity_p_gain") / 128.0, reg(table, "velocity_i_gain") / 65536.0
        pwm = self._pi(kvp * error, kvi, error * dt_ms, self._pwm_limit(table))
        return self._voltage(pwm / PWM_FULL, v)

    def _pi(self, proportional: float, ki: float, increment: float, limit: float) -> float:
        """P + I with conditional integration: the integral stops growing while the output saturates."""
        out = proportional + ki * (self._integral + increment)
        if abs(out) < limit:
            self._integral += increment
        return max(-limit, min(limit, out))

    def _position_loop(self, block: bytes, v: float, dt_ms: float, current_based: bool) -> float:
        table = block[:TABLE_SIZE]
        writes = PRIVATE.unpack_from(block, TABLE_SIZE)[3]
        if writes != self._goal_writes:  # a Goal Position write (or torque on): a new profile
            self._goal_writes = writes
            goal = reg(table, "goal_position") - self._offset(block)
            time_based = bool(reg(table, "drive_mode") & TIME_BASED)
            self.profile.start(goal, reg(table, "profile_velocity"), reg(table, "profile_acceleration"), time_based)
        self.profile.step(dt_ms)
        rate = v / (2.0 * math.pi) * PULSES_PER_REV / 1000.0  # pulses per ms
        error = self.profile.position - self.raw
        kpp, kpi = reg(table, "position_p_gain") / 128.0, reg(table, "position_i_gain") / 65536.0
        kpd = reg(table, "position_d_gain") / 16.0
        ff1, ff2 = reg(table, "feedforward_1st_gain") / 4.0, reg(table, "feedforward_2nd_gain") / 4.0
        pd = kpp * error + kpd * (self.profile.velocity - rate)
        pd += ff1 * self.profile.velocity + ff2 * self.profile.acceleration
        current_cap = reg(table, "current_limit") * CURRENT_UNIT * TORQUE_CONSTANT
        if current_based:  # the PID asks for a current, Goal Current limits it, Goal PWM the voltage
            limit = min(abs(reg(table, "goal_current")), reg(table, "current_limit"))
            current = self._pi(pd, kpi, error * dt_ms, limit)
            duty_max = self._pwm_limit(table) / PWM_FULL
            lo = self.stall_torque * (-duty_max - v / self.no_load_speed)
            hi = self.stall_torque * (duty_max - v / self.no_load_speed)
            tau = max(lo, min(hi, current * CURRENT_UNIT * TORQUE_CONSTANT))
            self.duty = tau / self.stall_torque + v / self.no_load_speed
            return tau
        pwm = self._pi(pd, kpi, error * dt_ms, self._pwm_limit(table))
        tau = self._voltage(pwm / PWM_FULL, v)
        return max(-current_cap, min(current_cap, tau))

    def _overload(self, table: bytes, tau: float, v: float, dt: float) -> float:
        """Count time at (near) stall current with the shaft stalled; trip Overload past 5 s."""
        if not reg(table, "shutdown") & OVERLOAD_BIT:
            return tau
        stalled = abs(v / VELOCITY_UNIT) <= reg(table, "moving_threshold")
        loaded = self.current >= OVERLOAD_CURRENT * self.stall_torque / TORQUE_CONSTANT
        self.overload_s = self.overload_s + dt if loaded and stalled else max(0.0, self.overload_s - dt)
        if self.overload_s < OVERLOAD_SECONDS:
            return tau
        # Report it to the servo's table (which turns torque off); output stops at once.
        self.overload_s = 0.0
        self.fault_seq = (self.fault_seq + 1) & 0xFF
        self.fault_bits = OVERLOAD_BIT
        self._tripped = True
        self.duty = 0.0
        return 0.0

    def sense(self, block: bytes, angle: float, velocity: float, torque: float) -> bytes:
        """The servo's present state from its joint's (motor side), packed for its sensor block."""
        table = block[:TABLE_SIZE]
        sign = -1.0 if reg(table, "drive_mode") & REVERSE else 1.0
        self.raw = CENTRE + round(sign * angle / (2.0 * math.pi) * PULSES_PER_REV)
        speed = round(sign * velocity / VELOCITY_UNIT)
        self.current = abs(torque) / TORQUE_CONSTANT
        current = round(sign * torque / TORQUE_CONSTANT / CURRENT_UNIT)
        mode = reg(table, "operating_mode")
        moving = abs(speed) > reg(table, "moving_threshold")
        status, traj, vtraj = 0, 0, 0
        if self._on and mode in POSITION_MODES:
            prf = self.profile
            traj, vtraj = round(prf.position), round(prf.velocity / VEL_UNIT)
            goal = reg(table, "goal_position") - self._offset(block)
            status = prf.kind | (0x02 if prf.ongoing else 0)
            status |= 0x01 if not prf.ongoing and abs(goal - self.raw) <= IN_POSITION_PULSES else 0
            status |= 0x08 if abs(prf.position - self.raw) > FOLLOWING_ERROR_PULSES else 0
            moving = moving or prf.ongoing
        elif self._on and mode == 1:
            vtraj = round(self.ramp.value)
            status = 0x02 if self.ramp.ongoing else 0
        pwm = round(self.duty * PWM_FULL)
        return SENSOR.pack(
            self.raw,
            speed,
            traj,
            vtraj,
            current,
            pwm,
            int(moving),
            status,
            self.fault_seq,
            self.fault_bits,
            min(65535, round(100.0 * self.heat)),
        )
