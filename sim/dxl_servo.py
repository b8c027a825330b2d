"""One Dynamixel XM430-W210 twin: its control table with the access rules, its control modes and its motor.

The servo serves the XM430 control table (`sim.dxl_table`) as the firmware does (EEPROM locked
while torque is on, range and limit checks, the Bus Watchdog, latched hardware errors) and turns
its goal current (mode 0) or goal position (mode 3, through the position PID) into the torque of
one joint of the world. Present values come from the motor side of that joint, at the servo's
resolution. The pty server of `sim.dxl_bus` puts several of them on one bus.
"""

from __future__ import annotations

import math
import time

from sim import dxl_protocol as p
from sim.dxl_table import BY_NAME, FIELDS, OPERATING_MODES, TABLE_SIZE, Field

TORQUE_CONSTANT = 3.0 / 2.3  # N m/A, the XM430-W210's stall ratio at 12 V
CURRENT_UNIT = 2.69e-3  # A per Goal/Present Current unit
VELOCITY_UNIT = 0.229 * 2.0 * math.pi / 60.0  # rad/s per Present Velocity unit
PULSES_PER_REV = 4096
CENTRE = 2048  # Present Position of a joint angle of 0
PWM_FULL = 885
WATCHDOG_UNIT = 0.020  # s per Bus Watchdog unit
WATCHDOG_EXPIRED = 0xFF  # the register reads -1 after expiry
GOAL_FIELDS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")


class ServoTwin:
    """One XM430-W210: its control table, access rules, watchdog, faults and motor model."""

    def __init__(self, dxl_id: int, stall_torque: float = 3.0, no_load_speed: float = 8.06) -> None:
        self.stall_torque = stall_torque
        self.no_load_speed = no_load_speed
        self.table = bytearray(TABLE_SIZE)
        self._boot = time.monotonic()
        self.reset_ram(eeprom=True)
        self.set("id", dxl_id)

    # -- table access ----------------------------------------------------------------------
    @property
    def dxl_id(self) -> int:
        return self.get("id")

    def get(self, name: str) -> int:
        f = BY_NAME[name]
        return int.from_bytes(self.table[f.addr : f.addr + f.size], "little", signed=f.signed)

    def set(self, name: str, value: int) -> None:
        f = BY_NAME[name]
        lo, hi = (-(1 << (8 * f.size - 1)), (1 << (8 * f.size - 1)) - 1) if f.signed else (0, (1 << 8 * f.size) - 1)
        self.table[f.addr : f.addr + f.size] = int(min(max(value, lo), hi)).to_bytes(f.size, "little", signed=f.signed)

    def reset_ram(self, eeprom: bool = False) -> None:
        """Power-on values of the RAM area (and of the EEPROM area too, for a factory reset)."""
        for f in FIELDS:
            if eeprom or not f.eeprom:
                self.set(f.name, f.default)
        self._integral = 0.0
        self.last_packet = time.monotonic()

    @property
    def alert(self) -> int:
        """The status packet's alert bit: set while a hardware error is latched."""
        return p.ALERT if self.get("hardware_error_status") else 0

    def read(self, addr: int, length: int) -> tuple[int, bytes]:
        """Error number and data of a READ."""
        if length < 1 or addr + length > TABLE_SIZE:
            return p.ERR_ACCESS, b""
        self.set("realtime_tick", int((time.monotonic() - self._boot) * 1000.0) % 32768)
        return 0, bytes(self.table[addr : addr + length])

    def write(self, addr: int, data: bytes) -> int:
        """Apply a WRITE if the table allows it; returns the error number (0 when applied)."""
        fields = [f for f in FIELDS if addr <= f.addr < addr + len(data)]
        covered = sum(f.size for f in fields)
        if not fields or fields[0].addr != addr or covered != len(data):
            return p.ERR_DATA_LENGTH
        for f in fields:
            value = int.from_bytes(data[f.addr - addr : f.addr - addr + f.size], "little", signed=f.signed)
            error = self._check(f, value)
            if error:
                return error
        for f in fields:
            value = int.from_bytes(data[f.addr - addr : f.addr - addr + f.size], "little", signed=f.signed)
            self._apply(f, value)
        return 0

    def _check(self, f: Field, value: int) -> int:
        if not f.writable or (f.eeprom and self.get("torque_enable")):
            return p.ERR_ACCESS
        if f.name in GOAL_FIELDS and self.get("bus_watchdog") == WATCHDOG_EXPIRED:
            return p.ERR_DATA_RANGE
        limits = {
            "operating_mode": value in OPERATING_MODES,
            "torque_enable": value in (0, 1),
            "return_delay_time": 0 <= value <= 254,
            "bus_watchdog": 0 <= value <= 127,
            "status_return_level": 0 <= value <= 2,
            "id": 0 <= value <= 252,
            "goal_current": abs(value) <= self.get("current_limit"),
            "goal_position": self.get("operating_mode") != 3
            or self.get("min_position_limit") <= value <= self.get("max_position_limit"),
        }
        if not limits.get(f.name, True):
            return p.ERR_DATA_LIMIT if f.name.startswith("goal") else p.ERR_DATA_RANGE
        if f.name == "torque_enable" and value and self.get("hardware_error_status"):
            return p.ERR_RESULT_FAIL
        return 0

    def _apply(self, f: Field, value: int) -> None:
        if f.name == "operating_mode" and value != self.get("operating_mode"):
            self.set("goal_current", self.get("current_limit"))  # as the firmware does
        if f.name == "torque_enable" and value and not self.get("torque_enable"):
            self.set("goal_position", self.get("present_position"))  # hold where it is
            self._integral = 0.0
        self.set(f.name, value)

    # -- time and faults -------------------------------------------------------------------
    def heard(self, now: float) -> None:
        """An instruction packet for this servo arrived: feed the watchdog."""
        self.last_packet = now

    def check_watchdog(self, now: float) -> None:
        """Stop the servo when its master has been silent for longer than the Bus Watchdog."""
        wd = self.get("bus_watchdog")
        if 0 < wd < WATCHDOG_EXPIRED and now - self.last_packet > wd * WATCHDOG_UNIT:
            self.set("bus_watchdog", WATCHDOG_EXPIRED)
            self.set("goal_current", 0)
            self.set("goal_velocity", 0)
            self.set("goal_position", self.get("present_position"))

    def raise_hardware_error(self, bits: int) -> None:
        """Latch Hardware Error Status bits: torque drops, only a reboot clears it."""
        self.set("hardware_error_status", self.get("hardware_error_status") | bits)
        self.set("torque_enable", 0)

    # -- the motor -------------------------------------------------------------------------
    def torque(self, velocity: float, dt: float) -> float:
        """The joint torque this servo applies now (N m), from its mode and goal values."""
        if not self.get("torque_enable"):
            return 0.0
        mode = self.get("operating_mode")
        if mode == 0:
            return self.get("goal_current") * CURRENT_UNIT * TORQUE_CONSTANT
        if mode == 3:
            return self._position_pid(velocity, dt)
        return 0.0  # the other modes are not modelled: the servo holds no torque

    def _position_pid(self, velocity: float, dt: float) -> float:
        """The XM430 position loop: PWM = KPP e + KPI sum(e) + KPD de/dt, as a voltage on the motor."""
        error = self.get("goal_position") - self.get("present_position")
        self._integral += error * dt * 1000.0  # the firmware integrates per millisecond
        kpp = self.get("position_p_gain") / 128.0
        kpi = self.get("position_i_gain") / 65536.0
        kpd = self.get("position_d_gain") / 16.0
        rate = -velocity / (2.0 * math.pi) * PULSES_PER_REV / 1000.0  # pulses per ms
        pwm = kpp * error + kpi * self._integral + kpd * rate
        limit = self.get("pwm_limit")
        duty = min(max(pwm, -limit), limit) / PWM_FULL
        # In voltage (PWM) control the back-EMF is not compensated: the torque-speed line applies.
        torque = self.stall_torque * (duty - velocity / self.no_load_speed)
        current_cap = self.get("current_limit") * CURRENT_UNIT * TORQUE_CONSTANT
        return min(max(torque, -current_cap), current_cap)

    def sense(self, angle: float, velocity: float, torque: float) -> None:
        """Present values from the motor side of the joint, at the servo's resolution."""
        position = CENTRE + self.get("homing_offset") + round(angle / (2.0 * math.pi) * PULSES_PER_REV)
        speed = round(velocity / VELOCITY_UNIT)
        self.set("present_position", position)
        self.set("present_velocity", speed)
        self.set("present_current", round(torque / TORQUE_CONSTANT / CURRENT_UNIT))
        self.set("moving", int(abs(speed) > self.get("moving_threshold")))
