"""The XM430-W210 control table (Protocol 2.0, firmware 48): addresses, sizes, access, defaults, limits."""

from __future__ import annotations

from dataclasses import dataclass

MODEL_NUMBER = 1030
FIRMWARE = 48
TABLE_SIZE = 662  # bytes up to Indirect Data 56 (661); undefined addresses in between read as 0
RAM_START = 64  # Torque Enable: the first RAM address, and the lowest an Indirect Address may hold
BAUD_RATES = {0: 9_600, 1: 57_600, 2: 115_200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000, 7: 4_500_000}
EXTENDED_RANGE = 1_048_575  # Goal Position in modes 4 and 5: -256 .. 256 revolutions


@dataclass(frozen=True)
class Field:
    """One control-table item: where it is, who may write it, its power-on value and valid range."""

    name: str
    addr: int
    size: int
    writable: bool
    eeprom: bool
    default: int
    signed: bool = False
    lo: int | None = None  # valid range of a write (Data Range error outside); None: any value
    hi: int | None = None


def _gain(name: str, addr: int, default: int) -> Field:
    return Field(name, addr, 2, True, False, default, lo=0, hi=16_383)


FIELDS_DIRECT = (
    Field("model_number", 0, 2, False, True, MODEL_NUMBER),
    Field("model_information", 2, 4, False, True, 0),
    Field("firmware_version", 6, 1, False, True, FIRMWARE),
    Field("id", 7, 1, True, True, 1, lo=0, hi=252),
    Field("baud_rate", 8, 1, True, True, 1, lo=0, hi=7),
    Field("return_delay_time", 9, 1, True, True, 250, lo=0, hi=254),
    Field("drive_mode", 10, 1, True, True, 0, lo=0, hi=13),
    Field("operating_mode", 11, 1, True, True, 3),
    Field("secondary_id", 12, 1, True, True, 255, lo=0, hi=255),
    Field("protocol_type", 13, 1, True, True, 2, lo=1, hi=2),
    Field("homing_offset", 20, 4, True, True, 0, signed=True, lo=-1_044_479, hi=1_044_479),
    Field("moving_threshold", 24, 4, True, True, 10, lo=0, hi=1023),
    Field("temperature_limit", 31, 1, True, True, 80, lo=0, hi=100),
    Field("max_voltage_limit", 32, 2, True, True, 160, lo=95, hi=160),
    Field("min_voltage_limit", 34, 2, True, True, 95, lo=95, hi=160),
    Field("pwm_limit", 36, 2, True, True, 885, lo=0, hi=885),
    Field("current_limit", 38, 2, True, True, 1193, lo=0, hi=1193),
    Field("velocity_limit", 44, 4, True, True, 200, lo=0, hi=1023),
    Field("max_position_limit", 48, 4, True, True, 4095, lo=0, hi=4095),
    Field("min_position_limit", 52, 4, True, True, 0, lo=0, hi=4095),
    Field("startup_configuration", 60, 1, True, True, 0, lo=0, hi=3),
    Field("shutdown", 63, 1, True, True, 52),
    Field("torque_enable", 64, 1, True, False, 0, lo=0, hi=1),
    Field("led", 65, 1, True, False, 0, lo=0, hi=1),
    Field("status_return_level", 68, 1, True, False, 2, lo=0, hi=2),
    Field("registered_instruction", 69, 1, False, False, 0),
    Field("hardware_error_status", 70, 1, False, False, 0),
    _gain("velocity_i_gain", 76, 1920),
    _gain("velocity_p_gain", 78, 100),
    _gain("position_d_gain", 80, 0),
    _gain("position_i_gain", 82, 0),
    _gain("position_p_gain", 84, 800),
    _gain("feedforward_2nd_gain", 88, 0),
    _gain("feedforward_1st_gain", 90, 0),
    Field("bus_watchdog", 98, 1, True, False, 0, lo=0, hi=127),
    Field("goal_pwm", 100, 2, True, False, 885, signed=True),
    Field("goal_current", 102, 2, True, False, 1193, signed=True),
    Field("goal_velocity", 104, 4, True, False, 0, signed=True),
    Field("profile_acceleration", 108, 4, True, False, 0, lo=0, hi=32_767),
    Field("profile_velocity", 112, 4, True, False, 0, lo=0, hi=32_767),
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


def indirect_address(n: int) -> int:
    """Address of Indirect Address n (1..56): 168.. for 1-28, 578.. for 29-56."""
    return 168 + 2 * (n - 1) if n <= 28 else 578 + 2 * (n - 29)


def indirect_data(n: int) -> int:
    """Address of Indirect Data n (1..56): 224.. for 1-28, 634.. for 29-56."""
    return 224 + (n - 1) if n <= 28 else 634 + (n - 29)


INDIRECT = range(1, 57)
# Indirect Address n points at Indirect Data n by default, which then is a plain byte of RAM.
FIELDS_INDIRECT = tuple(
    Field(f"indirect_address_{n}", indirect_address(n), 2, True, False, indirect_data(n), lo=RAM_START, hi=661)
    for n in INDIRECT
) + tuple(Field(f"indirect_data_{n}", indirect_data(n), 1, True, False, 0) for n in INDIRECT)
FIELDS = FIELDS_DIRECT + FIELDS_INDIRECT
BY_NAME = {f.name: f for f in FIELDS}
BY_ADDR = {a: f for f in FIELDS for a in range(f.addr, f.addr + f.size)}  # every byte to its item
DATA_TO_SLOT = {indirect_data(n): indirect_address(n) for n in INDIRECT}  # data byte -> its address item
OPERATING_MODES = {
    0: "current",
    1: "velocity",
    3: "position",
    4: "extended position",
    5: "current-based position",
    16: "PWM",
}
POSITION_MODES = (3, 4, 5)
GAIN_FIELDS = tuple(f.name for f in FIELDS_DIRECT if f.name.endswith("_gain"))
