"""One Dynamixel XM430-W210 twin's control table: access rules, indirect addressing, watchdog, faults.

`ServoTwin` serves the XM430 control table (`sim.dxl_table`) as firmware 48 does: EEPROM
locked while torque is on, range and limit checks, Indirect Address/Data, the Bus Watchdog,
CLEAR of the multi-turn count, latched hardware errors, and what a mode change resets. Its
bytes live in the bus's shared memory (`sim.dxl_shared`); the world side (`sim.dxl_motor`)
reads them and reports the present state, which `merge` copies in before a read.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from dtxd.sim import dxl_protocol as p
from dtxd.sim.dxl_shared import PRIVATE, SENSOR, BusLock, SeqBlock
from dtxd.sim.dxl_table import (
    BY_ADDR,
    BY_NAME,
    DATA_TO_SLOT,
    EXTENDED_RANGE,
    FIELDS,
    GAIN_FIELDS,
    OPERATING_MODES,
    RAM_START,
    TABLE_SIZE,
    Field,
)

PULSES_PER_REV = 4096
WATCHDOG_UNIT = 0.020  # s per Bus Watchdog unit
WATCHDOG_EXPIRED = 0xFF  # the register reads -1 after expiry
GOAL_FIELDS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")
CLEAR_MULTI_TURN = bytes([0x01, 0x44, 0x58, 0x4C, 0x22])  # CLEAR's parameters: option 1 and its key
DRIVE_MODE_BITS = 0x01 | 0x04 | 0x08  # reverse, time-based profile, torque on by goal update
TORQUE_ON_BY_GOAL = 0x08
VOLTAGE_BIT, OVERHEATING_BIT = 0x01, 0x04  # Hardware Error Status and Shutdown bits
AIR, SUPPLY = 30.0, 12.0  # C and V of a new twin's surroundings (`set_environment`)
# The fields the world side keeps up to date (see `merge`).
SENSED = frozenset(
    {
        "present_position",
        "present_velocity",
        "present_current",
        "present_pwm",
        "position_trajectory",
        "velocity_trajectory",
        "moving",
        "moving_status",
        "present_temperature",
        "present_input_voltage",
    }
)


class ServoTwin:
    """One XM430-W210's control table in shared memory, with the firmware's rules for it."""

    def __init__(self, table: SeqBlock, sensor: SeqBlock, lock: BusLock) -> None:
        self._block = table
        self.table = table.data[:TABLE_SIZE]
        self._private = table.data[TABLE_SIZE:]
        self._sensor = sensor
        self.lock = lock
        self._depth = 0

    # -- table access ----------------------------------------------------------------------
    @property
    def dxl_id(self) -> int:
        return self.table[BY_NAME["id"].addr]

    def get(self, name: str) -> int:
        """The value of a field; a present value is brought up to date from the world side first."""
        if name in SENSED:
            self.merge()
        return self._raw_get(BY_NAME[name])

    def _raw_get(self, f: Field) -> int:
        return int.from_bytes(self.table[f.addr : f.addr + f.size], "little", signed=f.signed)

    def set(self, name: str, value: int) -> None:
        """Store a value as the firmware would, clamped to the field's size (no access check)."""
        f = BY_NAME[name]
        bits = 8 * f.size
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if f.signed else (0, (1 << bits) - 1)
        data = int(min(max(value, lo), hi)).to_bytes(f.size, "little", signed=f.signed)
        with self.writing():
            self.table[f.addr : f.addr + f.size] = data

    @contextlib.contextmanager
    def writing(self) -> Iterator[None]:
        """Hold the bus lock and mark the table as being written (readers keep their last copy)."""
        with self.lock:
            if self._depth == 0:
                self._block.begin()
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
                if self._depth == 0:
                    self._block.end()

    def private(self) -> tuple[float, float, int, int, int, float, float, int]:
        """(realtime-tick origin, last packet heard, multi-turn offset, goal writes, faults merged, air C, supply V,
        unplugged)."""
        return PRIVATE.unpack_from(self._private)

    def _set_private(self, **changes: float) -> None:
        names = ("boot", "last_packet", "turn_offset", "goal_writes", "faults_merged", "air", "supply", "unplugged")
        values = dict(zip(names, self.private(), strict=True)) | changes
        with self.writing():
            PRIVATE.pack_into(self._private, 0, *(values[n] for n in names))

    def reset_ram(self, eeprom: bool = False) -> None:
        """Power-on values of the RAM area (and of the EEPROM area too, for a factory reset)."""
        with self.writing():
            for f in FIELDS:
                if eeprom or not f.eeprom:
                    self.set(f.name, f.default)
            now = time.monotonic()
            # At power-on the encoder knows one turn only: the multi-turn count starts again.
            raw = SENSOR.unpack(self._sensor.read())[0]
            self._set_private(boot=now, last_packet=now, turn_offset=-PULSES_PER_REV * (raw // PULSES_PER_REV))

    # -- the cable: in the daisy chain or pulled out ----------------------------------------
    @property
    def plugged(self) -> bool:
        """Whether the servo's cable is in the bus's daisy chain: powered and hearing the bus."""
        return not self.private()[7]

    def set_plugged(self, plugged: bool) -> None:
        """Pull the servo's cable out of the daisy chain, or plug it back in.

        The cable carries the supply too: pulled out, the servo is off (it hears nothing and
        drives nothing); plugged back in, it powers up as after a REBOOT, its EEPROM (ID, Baud
        Rate, ...) kept. A factory-new bus is set up one servo at a time this way.
        """
        with self.writing():
            self.reset_ram()
            self._set_private(unplugged=int(not plugged))

    # -- the surroundings: the air and the supply -----------------------------------------
    def set_environment(self, temperature: float | None = None, voltage: float | None = None) -> None:
        """The air around the servo (C) and its supply voltage (V): a hot room, a sagging supply.

        Present Temperature (146) reads the air plus the winding's heating from its current
        (`sim.dxl_motor`), Present Input Voltage (144) the supply. Outside the servo's limits
        (Temperature Limit 31, Max/Min Voltage Limit 32/34) it latches the overheating or the
        input voltage error where Shutdown (63) selects it, as the firmware does.
        """
        changes = {}
        if temperature is not None:
            changes["air"] = float(temperature)
        if voltage is not None:
            changes["supply"] = float(voltage)
        with self.writing():
            self._set_private(**changes)
            self.merge()

    def environment(self) -> tuple[float, float]:
        """(air temperature C, supply voltage V)."""
        return self.private()[5], self.private()[6]

    @property
    def alert(self) -> int:
        """The status packet's alert bit: set while a hardware error is latched."""
        return p.ALERT if self.table[BY_NAME["hardware_error_status"].addr] else 0

    # -- the world side's report -----------------------------------------------------------
    def merge(self) -> None:
        """Copy the world side's latest present state in; latch the hardware errors it found."""
        raw, vel, traj, vtraj, cur, pwm, moving, status, fault_seq, fault_bits, heat = SENSOR.unpack(
            self._sensor.read()
        )
        with self.writing():
            air, supply = self.environment()
            offset = self._raw_get(BY_NAME["homing_offset"]) + self.private()[2]
            for name, value in (
                ("present_position", raw + offset),
                ("position_trajectory", traj + offset),
                ("present_velocity", vel),
                ("velocity_trajectory", vtraj),
                ("present_current", cur),
                ("present_pwm", pwm),
                ("moving", moving),
                ("moving_status", status),
                ("present_temperature", round(air + heat / 100.0)),
                ("present_input_voltage", round(supply * 10.0)),
            ):
                self.set(name, value)
            if fault_seq != self.private()[4]:
                self._set_private(faults_merged=fault_seq)
                if fault_bits:
                    self.raise_hardware_error(fault_bits)
            self._check_limits()

    def _check_limits(self) -> None:
        """Latch the overheating (bit 2) and input voltage (bit 0) errors past the limits Shutdown selects."""
        shutdown = self._raw_get(BY_NAME["shutdown"])
        bits = 0
        if shutdown & OVERHEATING_BIT and self._raw_get(BY_NAME["present_temperature"]) > self._raw_get(
            BY_NAME["temperature_limit"]
        ):
            bits |= OVERHEATING_BIT
        volts = self._raw_get(BY_NAME["present_input_voltage"])
        low, high = self._raw_get(BY_NAME["min_voltage_limit"]), self._raw_get(BY_NAME["max_voltage_limit"])
        if shutdown & VOLTAGE_BIT and not low <= volts <= high:
            bits |= VOLTAGE_BIT
        if bits & ~self._raw_get(BY_NAME["hardware_error_status"]):
            self.raise_hardware_error(bits)

    def raise_hardware_error(self, bits: int) -> None:
        """Latch Hardware Error Status bits: torque drops, only a reboot clears it."""
        with self.writing():
            self.set("hardware_error_status", self._raw_get(BY_NAME["hardware_error_status"]) | bits)
            self.set("torque_enable", 0)

    # -- READ and WRITE --------------------------------------------------------------------
    def _target(self, addr: int) -> int:
        """Where a byte really is: an Indirect Data byte stands for the address its slot holds."""
        slot = DATA_TO_SLOT.get(addr)
        if slot is None:
            return addr
        target = int.from_bytes(self.table[slot : slot + 2], "little")
        # Pointing at Indirect Data (its own by default) makes it a plain byte of RAM.
        return addr if target in DATA_TO_SLOT or not RAM_START <= target < TABLE_SIZE else target

    def read(self, addr: int, length: int) -> tuple[int, bytes]:
        """Error number and data of a READ (the caller merged the present state in)."""
        if length < 1 or addr + length > TABLE_SIZE:
            return p.ERR_ACCESS, b""
        with self.writing():
            self.set("realtime_tick", int((time.monotonic() - self.private()[0]) * 1000.0) % 32768)
            return 0, bytes(self.table[self._target(a)] for a in range(addr, addr + length))

    def write(self, addr: int, data: bytes) -> int:
        """Apply a WRITE if the table allows it; returns the error number (0 when applied)."""
        if not data or addr + len(data) > TABLE_SIZE:
            return p.ERR_ACCESS
        targets = {self._target(addr + k): b for k, b in enumerate(data)}
        fields = sorted({BY_ADDR.get(t) for t in targets} - {None}, key=lambda f: f.addr)
        if not fields or any(t not in BY_ADDR for t in targets):
            return p.ERR_ACCESS  # an address the table does not define
        if any(not f.writable for f in fields):
            return p.ERR_ACCESS  # read-only, however much of it is written
        values = []
        for f in fields:
            if any(a not in targets for a in range(f.addr, f.addr + f.size)):
                return p.ERR_DATA_LENGTH  # a part of a multi-byte item
            value = int.from_bytes(bytes(targets[a] for a in range(f.addr, f.addr + f.size)), "little", signed=f.signed)
            error = self._check(f, value)
            if error:
                return error
            values.append((f, value))
        with self.writing():
            for f, value in values:
                self._apply(f, value)
        return 0

    def _check(self, f: Field, value: int) -> int:
        if not f.writable or (f.eeprom and self.get("torque_enable")):
            return p.ERR_ACCESS
        if f.name in GOAL_FIELDS and self.get("bus_watchdog") == WATCHDOG_EXPIRED:
            return p.ERR_DATA_RANGE
        if (f.lo is not None and not f.lo <= value <= f.hi) or (
            f.name == "operating_mode" and value not in OPERATING_MODES
        ):
            return p.ERR_DATA_RANGE
        if f.name == "drive_mode" and value & ~DRIVE_MODE_BITS:
            return p.ERR_DATA_RANGE
        if f.name in GOAL_FIELDS and abs(value) > self._goal_limit(f.name, value):
            return p.ERR_DATA_LIMIT
        if f.name == "torque_enable" and value and self.get("hardware_error_status"):
            return p.ERR_RESULT_FAIL
        return 0

    def _goal_limit(self, name: str, value: int) -> int:
        """The largest magnitude a goal may have now (Data Limit error beyond it)."""
        if name == "goal_position":
            if self.get("operating_mode") == 3:
                lo, hi = self.get("min_position_limit"), self.get("max_position_limit")
                return abs(value) if lo <= value <= hi else -1
            return EXTENDED_RANGE
        limit = {"goal_pwm": "pwm_limit", "goal_current": "current_limit", "goal_velocity": "velocity_limit"}[name]
        return self.get(limit)

    def _apply(self, f: Field, value: int) -> None:
        if f.name == "operating_mode" and value != self.get("operating_mode"):
            # As the firmware does: the profile, the output limits and the gains start afresh.
            for name in ("profile_velocity", "profile_acceleration"):
                self.set(name, 0)
            self.set("goal_pwm", self.get("pwm_limit"))
            self.set("goal_current", self.get("current_limit"))
            for name in GAIN_FIELDS:
                self.set(name, BY_NAME[name].default)
        if f.name == "torque_enable" and value and not self.get("torque_enable"):
            self.set("goal_position", self.get("present_position"))  # hold where it is
            self._set_private(goal_writes=(self.private()[3] + 1) & 0xFF)
        by_goal = f.name in GOAL_FIELDS and self.get("drive_mode") & TORQUE_ON_BY_GOAL
        if by_goal and not self.get("torque_enable") and not self.get("hardware_error_status"):
            self._apply(BY_NAME["torque_enable"], 1)
        if f.name == "goal_position":
            self._set_private(goal_writes=(self.private()[3] + 1) & 0xFF)  # a new profile starts
        self.set(f.name, value)

    # -- other instructions ----------------------------------------------------------------
    def clear(self, params: bytes) -> int:
        """CLEAR: bring Present Position back within one turn; only while the servo stands still."""
        if params != CLEAR_MULTI_TURN:
            return p.ERR_DATA_RANGE
        if self.get("moving"):
            return p.ERR_RESULT_FAIL
        with self.writing():
            turns = (self.get("present_position") - self.get("homing_offset")) // PULSES_PER_REV
            if turns:
                self._set_private(turn_offset=self.private()[2] - PULSES_PER_REV * turns)
                # The goal moves with the count, so that nothing turns.
                self.set("goal_position", self.get("goal_position") - PULSES_PER_REV * turns)
                self.merge()
        return 0

    def factory_reset(self, option: int) -> None:
        """FACTORY_RESET: 0xFF everything, 0x01 all but the ID, 0x02 all but the ID and baud rate."""
        keep = {"id": self.get("id"), "baud_rate": self.get("baud_rate")}
        with self.writing():
            self.reset_ram(eeprom=True)
            if option in (0x01, 0x02):
                self.set("id", keep["id"])
            if option == 0x02:
                self.set("baud_rate", keep["baud_rate"])

    # -- time ------------------------------------------------------------------------------
    def heard(self, now: float) -> None:
        """An instruction packet for this servo arrived: feed the watchdog."""
        self._set_private(last_packet=now)

    def check_watchdog(self, now: float) -> None:
        """Stop the servo when its master has been silent for longer than the Bus Watchdog."""
        wd = self.get("bus_watchdog")
        if 0 < wd < WATCHDOG_EXPIRED and now - self.private()[1] > wd * WATCHDOG_UNIT:
            with self.writing():
                self.set("bus_watchdog", WATCHDOG_EXPIRED)
                for name in ("goal_pwm", "goal_current", "goal_velocity"):
                    self.set(name, 0)
                self.set("goal_position", self.get("present_position"))
                self._set_private(goal_writes=(self.private()[3] + 1) & 0xFF)
