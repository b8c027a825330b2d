"""The XM430-W210 control table (Protocol 2.0, firmware 48): addresses, sizes, access, defaults."""

from __future__ import annotations

from dataclasses import dataclass

MODEL_NUMBER = 1030
FIRMWARE = 48
TABLE_SIZE = 147  # bytes up to Present Temperature; indirect addresses are not served


@dataclass(frozen=True)
class Field:
    """One control-table item."""

    name: str
    addr: int
    size: int
    writable: bool
    eeprom: bool
    default: int
    signed: bool = False


FIELDS = (
    Field("model_number", 0, 2, False, True, MODEL_NUMBER),
    Field("model_information", 2, 4, False, True, 0),
    Field("firmware_version", 6, 1, False, True, FIRMWARE),
    Field("id", 7, 1, True, True, 1),
    Field("baud_rate", 8, 1, True, True, 1),
    Field("return_delay_time", 9, 1, True, True, 250),
    Field("drive_mode", 10, 1, True, True, 0),
    Field("operating_mode", 11, 1, True, True, 3),
    Field("secondary_id", 12, 1, True, True, 255),
    Field("protocol_type", 13, 1, True, True, 2),
    Field("homing_offset", 20, 4, True, True, 0, signed=True),
    Field("moving_threshold", 24, 4, True, True, 10),
    Field("temperature_limit", 31, 1, True, True, 80),
    Field("max_voltage_limit", 32, 2, True, True, 160),
    Field("min_voltage_limit", 34, 2, True, True, 95),
    Field("pwm_limit", 36, 2, True, True, 885),
    Field("current_limit", 38, 2, True, True, 1193),
    Field("velocity_limit", 44, 4, True, True, 200),
    Field("max_position_limit", 48, 4, True, True, 4095),
    Field("min_position_limit", 52, 4, True, True, 0),
    Field("startup_configuration", 60, 1, True, True, 0),
    Field("shutdown", 63, 1, True, True, 52),
    Field("torque_enable", 64, 1, True, False, 0),
    Field("led", 65, 1, True, False, 0),
    Field("status_return_level", 68, 1, True, False, 2),
    Field("registered_instruction", 69, 1, False, False, 0),
    Field("hardware_error_status", 70, 1, False, False, 0),
    Field("velocity_i_gain", 76, 2, True, False, 1920),
    Field("velocity_p_gain", 78, 2, True, False, 100),
    Field("position_d_gain", 80, 2, True, False, 0),
    Field("position_i_gain", 82, 2, True, False, 0),
    Field("position_p_gain", 84, 2, True, False, 800),
    Field("feedforward_2nd_gain", 88, 2, True, False, 0),
    Field("feedforward_1st_gain", 90, 2, True, False, 0),
    Field("bus_watchdog", 98, 1, True, False, 0),
    Field("goal_pwm", 100, 2, True, False, 885, signed=True),
    Field("goal_current", 102, 2, True, False, 1193, signed=True),
    Field("goal_velocity", 104, 4, True, False, 0, signed=True),
    Field("profile_acceleration", 108, 4, True, False, 0),
    Field("profile_velocity", 112, 4, True, False, 0),
    Field("goal_position", 116, 4, True, False, 2048, signed=True),
    Field("realtime_tick", 120, 2, False, False, 0),
    Field("moving", 122, 1, False, False, 0),
    Field("moving_status", 123, 1, False, False, 0),
    Field("present_pwm", 124, 2, False, False, 0, signed=True),
    Field("present_current", 126, 2, False, False, 0, signed=True),
    Field("present_velocity", 128, 4, False, False, 0, signed=True),
    Field("present_position", 132, 4, False, False, 2048, signed=True),
    Field("velocity_trajectory", 136, 4, False, False, 0, signed=True),
    Field("position_trajectory", 140, 4, False, False, 0, signed=True),
    Field("present_input_voltage", 144, 2, False, False, 120),
    Field("present_temperature", 146, 1, False, False, 30),
)
BY_NAME = {f.name: f for f in FIELDS}
OPERATING_MODES = {
    0: "current",
    1: "velocity",
    3: "position",
    4: "extended position",
    5: "current-based position",
    16: "PWM",
}
