"""The XM430-W210 control table as the driver uses it: addresses, the state read's layout, error codes.

Addresses and units come from the ROBOTIS e-manual (../shared/reference/dynamixel-xm430.md);
they are written here and not shared with the servo twin, so that each checks the other.
"""

from __future__ import annotations

MODEL_XM430_W210 = 1030
ADDR_ID, ADDR_BAUD_RATE, ADDR_DRIVE_MODE, ADDR_HOMING_OFFSET = 7, 8, 10, 20  # EEPROM (bring-up)
ADDR_RETURN_DELAY, ADDR_OPERATING_MODE, ADDR_TORQUE_ENABLE = 9, 11, 64
ADDR_HARDWARE_ERROR, ADDR_BUS_WATCHDOG, ADDR_GOAL_CURRENT = 70, 98, 102
ADDR_REALTIME_TICK, ADDR_PRESENT_CURRENT, ADDR_PRESENT_VELOCITY, ADDR_PRESENT_POSITION = 120, 126, 128, 132
# One read covers Torque Enable (64) .. Present Position (132..135): a servo whose torque was
# turned off (by another master, or a power loss that rebooted it) and a watchdog expiry show in
# the same transaction that reads the state. 72 bytes: at 1 Mbit/s 0.34 ms more per servo than
# the 38 bytes from the Bus Watchdog on.
ADDR_STATE = ADDR_TORQUE_ENABLE
STATE_LEN = ADDR_PRESENT_POSITION + 4 - ADDR_STATE
OFFSET_TORQUE, OFFSET_WATCHDOG = ADDR_TORQUE_ENABLE - ADDR_STATE, ADDR_BUS_WATCHDOG - ADDR_STATE
OFFSET_TICK, OFFSET_CURRENT = ADDR_REALTIME_TICK - ADDR_STATE, ADDR_PRESENT_CURRENT - ADDR_STATE
OFFSET_VELOCITY, OFFSET_POSITION = ADDR_PRESENT_VELOCITY - ADDR_STATE, ADDR_PRESENT_POSITION - ADDR_STATE
OFFSET_HARDWARE_ERROR = ADDR_HARDWARE_ERROR - ADDR_STATE
WATCHDOG_EXPIRED = 0xFF
# The slow poll (`drivers.xm430_health`): Present Input Voltage (144, 2 bytes, 0.1 V) and Present
# Temperature (146, 1 byte, C) in one read; the limits they are judged by, read once at configure.
ADDR_PRESENT_INPUT_VOLTAGE, ADDR_PRESENT_TEMPERATURE = 144, 146
ADDR_HEALTH, HEALTH_LEN = ADDR_PRESENT_INPUT_VOLTAGE, 3
ADDR_TEMPERATURE_LIMIT, ADDR_MAX_VOLTAGE_LIMIT, ADDR_MIN_VOLTAGE_LIMIT = 31, 32, 34  # EEPROM: 1, 2, 2 bytes
# Current Limit (38, EEPROM, 2 bytes, Goal Current units; factory 1193): the servo refuses a Goal
# Current beyond it (Data Limit error; a SYNC_WRITE, which has no reply, is then simply not taken).
ADDR_CURRENT_LIMIT, CURRENT_LIMIT_MAX = 38, 1193
TEMPERATURE_LIMIT, MAX_VOLTAGE_LIMIT, MIN_VOLTAGE_LIMIT = 80, 160, 95  # factory values: C, 0.1 V, 0.1 V
MODE_CURRENT = 0
OPERATING_MODES = {
    0: "current",
    1: "velocity",
    3: "position",
    4: "extended position",
    5: "current-based position",
    16: "PWM",
}
DRIVE_MODE_NORMAL = 0  # bit 0 reverse, bit 2 time-based profile, bit 3 torque on by goal update: all off
# Baud Rate (8): the value to write for each rate, bit/s.
BAUD_RATE_VALUES = {
    9_600: 0,
    57_600: 1,
    115_200: 2,
    1_000_000: 3,
    2_000_000: 4,
    3_000_000: 5,
    4_000_000: 6,
    4_500_000: 7,
}
PULSES_PER_REV = 4096  # Present Position units per turn
ALERT_BIT = 0x80
HARDWARE_ERRORS = {
    0: "input voltage error",
    2: "overheating error",
    3: "motor encoder error",
    4: "electrical shock error",
    5: "overload error",
}
PACKET_ERRORS = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}


def hardware_error_meaning(status: int) -> str:
    """Hardware Error Status bits in words."""
    names = [name for bit, name in HARDWARE_ERRORS.items() if status & (1 << bit)]
    return ", ".join(names) or f"unknown bits 0x{status:02x}"
