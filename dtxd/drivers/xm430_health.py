"""The servos' health: temperature, input voltage and Hardware Error Status, judged by each servo's limits.

An XM430 stops itself past its limits: above Temperature Limit (31, 80 C from the factory) it
latches the overheating error and, as Shutdown (63) selects by default, drops torque; outside
Min/Max Voltage Limit (34/32, 9.5 / 16.0 V) it flags an input voltage error (torque off only
where Shutdown selects it, not by default). The driver (`drivers.xm430`) reads

- Hardware Error Status (70) with every state read: it lies inside that block, so it costs
  nothing;
- Present Input Voltage (144) and Present Temperature (146) once every `POLL_PERIOD`, in one
  SYNC_READ of 3 bytes per servo, queued on the bus thread after a write, so that it runs
  while the control task computes rather than between its read and its write;
- the limits once, when the bus is configured (a builder may have lowered them).

`Health` keeps the latest of each, and a warning per servo and kind while a value is past its
limit. Each warning is logged once when the value crosses the limit, and an info line when it
is back inside by the hysteresis (so a reading flickering at the limit is not a log line a
second). `as_dict` is what the daemon publishes on `state` and in `status`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

from dtxd.drivers.xm430_table import (
    MAX_VOLTAGE_LIMIT,
    MIN_VOLTAGE_LIMIT,
    TEMPERATURE_LIMIT,
    hardware_error_meaning,
)

log = logging.getLogger(__name__)

POLL_PERIOD = 1.0  # s between polls of Present Input Voltage and Present Temperature
TEMPERATURE_HYSTERESIS = 2  # C below the limit before a temperature warning ends
VOLTAGE_HYSTERESIS = 0.2  # V inside a limit before a voltage warning ends
KINDS = ("temperature", "overvoltage", "undervoltage", "hardware")  # the warnings of a servo, in this order


@dataclass(frozen=True)
class Limits:
    """One servo's own limits (its EEPROM), in C and V; the factory values until read."""

    temperature: int = TEMPERATURE_LIMIT
    max_voltage: float = MAX_VOLTAGE_LIMIT / 10
    min_voltage: float = MIN_VOLTAGE_LIMIT / 10

    @classmethod
    def parse(cls, block: bytes) -> Limits:
        """From the 5 bytes at Temperature Limit (31): 31 C, 32-33 Max and 34-35 Min Voltage Limit (0.1 V)."""
        return cls(block[0], int.from_bytes(block[1:3], "little") / 10, int.from_bytes(block[3:5], "little") / 10)

    def as_dict(self) -> dict:
        return {"temperature": self.temperature, "max_voltage": self.max_voltage, "min_voltage": self.min_voltage}


class Health:
    """The latest temperature, input voltage and hardware error of each servo, and the warnings in force.

    Written on the bus thread, read from any: every change builds a new document (`as_dict`
    hands out that one, never a half-updated one).
    """

    def __init__(self, ids: tuple[int, ...], name: str) -> None:
        self.ids, self.name = ids, name
        self.limits = dict.fromkeys(ids, Limits())
        self.temperature: dict[int, int | None] = dict.fromkeys(ids)  # C
        self.voltage: dict[int, float | None] = dict.fromkeys(ids)  # V
        self.hardware_error = dict.fromkeys(ids, 0)  # Hardware Error Status bits
        self.polled = -math.inf  # host monotonic s of the last poll
        self.polls = 0  # polls of voltage and temperature that succeeded
        self.poll_failures = 0  # and that failed (the state reads report the bus's own trouble)
        self._warnings: dict[tuple[int, str], str] = {}  # (servo, kind) -> the warning, while it holds
        self._doc = self._build()

    # -- what the bus read -----------------------------------------------------------------
    def set_limits(self, dxl_id: int, limits: Limits) -> None:
        self.limits[dxl_id] = limits
        self._changed()

    def update(self, readings: dict[int, tuple[float, int]], now: float | None = None) -> None:
        """A poll's readings, servo ID -> (input voltage V, temperature C)."""
        self.polled = time.monotonic() if now is None else now
        self.polls += 1
        for dxl_id, (volts, celsius) in readings.items():
            self.voltage[dxl_id], self.temperature[dxl_id] = volts, celsius
            self._judge_temperature(dxl_id)
            self._judge_voltage(dxl_id)
        self._changed()

    def failed(self, reason: str) -> None:
        """A poll that got no answer: counted, and logged at debug (the cycle's reads report a bus fault)."""
        self.poll_failures += 1
        log.debug("%s: servo health poll failed: %s", self.name, reason)
        self._changed()

    def hardware(self, status: dict[int, int]) -> None:
        """Hardware Error Status as last read (servo ID -> bits); cheap when nothing changed (every tick)."""
        changed = False
        for dxl_id in self.ids:
            bits = status.get(dxl_id, self.hardware_error[dxl_id])
            if bits != self.hardware_error[dxl_id]:
                self.hardware_error[dxl_id] = bits
                meaning = f"hardware error 0x{bits:02x} ({hardware_error_meaning(bits)})"
                self._set(dxl_id, "hardware", bool(bits), bool(bits), meaning, "no hardware error latched any more")
                changed = True
        if changed:
            self._changed()

    # -- judging -----------------------------------------------------------------------------
    def _judge_temperature(self, dxl_id: int) -> None:
        t, limit = self.temperature[dxl_id], self.limits[dxl_id].temperature
        self._set(
            dxl_id,
            "temperature",
            t > limit,
            t > limit - TEMPERATURE_HYSTERESIS,
            f"temperature {t} C, above its Temperature Limit {limit} C (it shuts itself down: let it cool)",
            f"temperature {t} C, back under its Temperature Limit {limit} C",
        )

    def _judge_voltage(self, dxl_id: int) -> None:
        v, lim = self.voltage[dxl_id], self.limits[dxl_id]
        self._set(
            dxl_id,
            "overvoltage",
            v > lim.max_voltage,
            v > lim.max_voltage - VOLTAGE_HYSTERESIS,
            f"input voltage {v:.1f} V, above its Max Voltage Limit {lim.max_voltage:.1f} V",
            f"input voltage {v:.1f} V, back under its Max Voltage Limit {lim.max_voltage:.1f} V",
        )
        self._set(
            dxl_id,
            "undervoltage",
            v < lim.min_voltage,
            v < lim.min_voltage + VOLTAGE_HYSTERESIS,
            f"input voltage {v:.1f} V, below its Min Voltage Limit {lim.min_voltage:.1f} V (is the supply sagging?)",
            f"input voltage {v:.1f} V, back over its Min Voltage Limit {lim.min_voltage:.1f} V",
        )

    def _set(self, dxl_id: int, kind: str, over: bool, still: bool, warning: str, cleared: str) -> None:
        """Start the warning when `over`; keep it while `still` (the hysteresis); log each crossing once."""
        key = (dxl_id, kind)
        if key not in self._warnings:
            if over:
                self._warnings[key] = f"servo {dxl_id}: {warning}"
                log.warning("%s: servo %d: %s", self.name, dxl_id, warning)
        elif still:
            self._warnings[key] = f"servo {dxl_id}: {warning}"  # the latest reading in its words, not logged again
        else:
            del self._warnings[key]
            log.info("%s: servo %d: %s", self.name, dxl_id, cleared)

    # -- what is published -----------------------------------------------------------------
    @property
    def warnings(self) -> list[str]:
        """The warnings in force, servo by servo."""
        return [self._warnings[k] for k in sorted(self._warnings, key=lambda k: (k[0], KINDS.index(k[1])))]

    def _changed(self) -> None:
        self._doc = self._build()

    def _build(self) -> dict:
        ids = self.ids
        return {
            "ids": list(ids),
            "temperature": [self.temperature[i] for i in ids],
            "voltage": [self.voltage[i] for i in ids],
            "hardware_error": [self.hardware_error[i] for i in ids],
            "warning": bool(self._warnings),
            "warnings": self.warnings,
        }

    def as_dict(self, now: float | None = None, full: bool = False) -> dict:
        """ids, temperature (C), voltage (V), hardware_error (bits) per servo, warning(s), age (s since the poll).

        `full` adds each servo's limits and the poll counters (the status document).
        """
        now = time.monotonic() if now is None else now
        doc = {**self._doc, "age": now - self.polled if self.polls else None}
        if full:
            doc["limits"] = [self.limits[i].as_dict() for i in self.ids]
            doc["polls"], doc["poll_failures"] = self.polls, self.poll_failures
        return doc
