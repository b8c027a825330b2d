"""Issue 13 in motion: the twin's operating modes, overload protection and profiles, through dynamixel-sdk.

A user's script sets the servo up over the pty as on the real XM430-W210; the test steps the
world (`BusPhysics.advance`, in whole 6.7 ms servo-loop updates) between the script's reads,
so times are exact. Shoulder (ID 1) positive angles swing the stick into the drum near 0.1
rad, so the moves here go negative, away from it, unless they test the stops.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead

from dtxd.sim.dxl_profile import ACC_UNIT, VEL_UNIT
from tests.support.dxl_sdk import pulses, read, run_for, twin_rig, write

MODE, DRIVE_MODE, SHUTDOWN, TORQUE, HW_ERROR = 11, 10, 63, 64, 70
GOAL_PWM, GOAL_CURRENT, GOAL_VELOCITY, PROFILE_ACC, PROFILE_VEL, GOAL_POSITION = 100, 102, 104, 108, 112, 116
MOVING, MOVING_STATUS, PRESENT_PWM, PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION = 122, 123, 124, 126, 128, 132
VELOCITY_TRAJECTORY, POSITION_TRAJECTORY = 136, 140
SHOULDER_STOP = pulses(-1.8)  # 875
ALERT, RESULT_FAIL, DATA_LIMIT, OVERLOAD = 0x80, 1, 6, 0x20
STALL_CURRENT = round(2.3 / 2.69e-3)  # 855 units: 3.0 N m at 12 V


@pytest.fixture
def rig():
    with twin_rig() as r:
        yield r


def arm(rig, mode: int, *setup: tuple[int, int, int]) -> None:
    """Servo 1 in `mode` with torque on and `setup` writes (addr, size, value); servo 2 holds the elbow."""
    port, ph = rig.port, rig.ph
    assert write(ph, port, 1, MODE, 1, mode) == 0
    assert write(ph, port, 2, TORQUE, 1, 1) == 0
    assert write(ph, port, 1, TORQUE, 1, 1) == 0
    for addr, size, value in setup:
        assert write(ph, port, 1, addr, size, value) == 0


def sample(rig, addr: int, size: int, start: float, stop: float, every: float = 0.05) -> list[int]:
    """Run the world from `start` to `stop` s (since now) and read one item every `every` s of it."""
    run_for(rig.physics, start)
    values = []
    for _ in range(round((stop - start) / every)):
        run_for(rig.physics, every)
        values.append(read(rig.ph, rig.port, 1, addr, size))
    return values


# -- item 4: operating modes ------------------------------------------------------------------
def test_velocity_mode_ramps_to_goal_velocity_and_holds_it(rig) -> None:
    arm(rig, 1, (PROFILE_ACC, 4, 20), (GOAL_VELOCITY, 4, -100))
    run_for(rig.physics, 0.160)  # t1 = 64 x 100 / 20 = 320 ms: halfway up the ramp
    assert read(rig.ph, rig.port, 1, VELOCITY_TRAJECTORY, 4) == -50
    speeds = sample(rig, PRESENT_VELOCITY, 4, 0.3, 0.6)
    assert -112 < np.mean(speeds) < -88, speeds  # -100 x 0.229 rpm = -2.4 rad/s
    assert read(rig.ph, rig.port, 1, GOAL_VELOCITY, 4) == -100


def test_pwm_mode_drives_the_motor_at_goal_pwm(rig) -> None:
    assert write(rig.ph, rig.port, 1, MODE, 1, 16) == 0
    assert write(rig.ph, rig.port, 1, GOAL_PWM, 2, 900) == DATA_LIMIT  # beyond PWM Limit 885
    arm(rig, 16, (GOAL_PWM, 2, -300))
    speeds = sample(rig, PRESENT_VELOCITY, 4, 0.3, 0.6)
    # 300 / 885 of the no-load 77 rpm is 114 units, less the gear train's losses.
    assert -118 < np.mean(speeds) < -90, speeds
    assert read(rig.ph, rig.port, 1, PRESENT_PWM, 2) == -300


def test_extended_position_mode_takes_goals_beyond_one_turn_and_reaches_them(rig) -> None:
    assert write(rig.ph, rig.port, 1, TORQUE, 1, 1) == 0
    assert write(rig.ph, rig.port, 1, GOAL_POSITION, 4, 4096 + 200) == DATA_LIMIT  # mode 3: 0..4095
    assert write(rig.ph, rig.port, 1, TORQUE, 1, 0) == 0
    arm(rig, 4, (GOAL_POSITION, 4, 4096 + 200))
    assert write(rig.ph, rig.port, 1, GOAL_POSITION, 4, 1048) == 0
    run_for(rig.physics, 1.5)
    assert abs(read(rig.ph, rig.port, 1, PRESENT_POSITION, 4) - 1048) < 30


def test_current_based_position_mode_limits_the_current_to_goal_current(rig) -> None:
    assert write(rig.ph, rig.port, 1, MODE, 1, 5) == 0
    # A mode change resets Goal PWM and Goal Current to their limits and the profile to 0.
    assert [read(rig.ph, rig.port, 1, a, n) for a, n in ((GOAL_PWM, 2), (GOAL_CURRENT, 2), (PROFILE_VEL, 4))] == [
        885,
        1193,
        0,
    ]
    arm(rig, 5, (GOAL_CURRENT, 2, 100), (GOAL_POSITION, 4, 0))  # into the -1.8 rad stop
    run_for(rig.physics, 1.5)
    assert abs(read(rig.ph, rig.port, 1, PRESENT_POSITION, 4) - SHOULDER_STOP) < 20
    assert read(rig.ph, rig.port, 1, PRESENT_CURRENT, 2) == -100
    assert read(rig.ph, rig.port, 1, MOVING_STATUS, 1) & 0x08  # Following Error: it cannot get there


# -- item 6: overload protection --------------------------------------------------------------
def test_pressing_a_stop_at_full_output_trips_overload_and_turns_torque_off(rig) -> None:
    port, ph = rig.port, rig.ph
    arm(rig, 3, (GOAL_POSITION, 4, 0))  # a ROBOTIS example's default goal: into the stop
    run_for(rig.physics, 4.5)
    assert abs(read(ph, port, 1, PRESENT_POSITION, 4) - SHOULDER_STOP) < 20  # the stop gives a little
    assert abs(read(ph, port, 1, PRESENT_CURRENT, 2) + STALL_CURRENT) < 10  # full output, stalled
    assert read(ph, port, 1, HW_ERROR, 1) == 0
    run_for(rig.physics, 1.5)  # past 5 s at stall current
    value, result, error = ph.read1ByteTxRx(port, 1, HW_ERROR)
    assert (value, result, error) == (OVERLOAD, COMM_SUCCESS, ALERT)  # the alert bit in the status
    assert ph.read1ByteTxRx(port, 1, TORQUE) == (0, COMM_SUCCESS, ALERT)
    assert ph.ping(port, 1) == (1030, COMM_SUCCESS, ALERT)
    assert ph.read1ByteTxRx(port, 2, TORQUE) == (1, COMM_SUCCESS, 0)  # the other servo is fine
    assert write(ph, port, 1, TORQUE, 1, 1) == ALERT | RESULT_FAIL
    group = GroupSyncRead(port, ph, HW_ERROR, 1)
    group.addParam(1)
    assert group.txRxPacket() == COMM_SUCCESS and group.getData(1, HW_ERROR, 1) == OVERLOAD
    run_for(rig.physics, 0.1)
    assert abs(read_unchecked(rig, PRESENT_CURRENT, 2)) < 20  # no torque
    assert ph.reboot(port, 1) == (COMM_SUCCESS, ALERT)  # the reboot's own status still has it
    assert read(ph, port, 1, HW_ERROR, 1) == 0
    assert write(ph, port, 1, TORQUE, 1, 1) == 0


def read_unchecked(rig, addr: int, size: int) -> int:
    """A READ that keeps the alert bit out of the way: the value only, signed."""
    value, result, _ = {2: rig.ph.read2ByteTxRx, 4: rig.ph.read4ByteTxRx}[size](rig.port, 1, addr)
    assert result == COMM_SUCCESS
    return value - (1 << (8 * size)) if value >= 1 << (8 * size - 1) else value


@pytest.mark.parametrize(
    ("eeprom", "mode", "setup"),
    [
        (((SHUTDOWN, 1, 0x14),), 3, ((GOAL_POSITION, 4, 0),)),  # Shutdown without its overload bit (5)
        ((), 0, ((GOAL_CURRENT, 2, -86),)),  # dtxd's 0.3 N m ceiling, pressed into the stop
    ],
    ids=["shutdown-without-overload", "dtxd-current"],
)
def test_no_overload_without_its_shutdown_bit_or_below_stall_current(rig, eeprom, mode, setup) -> None:
    for addr, size, value in eeprom:
        assert write(rig.ph, rig.port, 1, addr, size, value) == 0
    arm(rig, mode, *setup)
    run_for(rig.physics, 3.0)
    assert abs(read(rig.ph, rig.port, 1, PRESENT_POSITION, 4) - SHOULDER_STOP) < 20
    run_for(rig.physics, 5.0)
    assert read(rig.ph, rig.port, 1, HW_ERROR, 1) == 0
    assert read(rig.ph, rig.port, 1, TORQUE, 1) == 1


# -- item 7: profiles and Moving / Moving Status ------------------------------------------------
def test_trapezoidal_profile_keeps_the_e_manual_times(rig) -> None:
    port, ph = rig.port, rig.ph
    arm(rig, 3, (PROFILE_VEL, 4, 100), (PROFILE_ACC, 4, 50), (GOAL_POSITION, 4, 2048 - 1000))
    a, vmax = 50 * ACC_UNIT, 100 * VEL_UNIT  # pulses/ms^2, pulses/ms
    t1, t3 = 64 * 100 / 50, 64 * 1000 / 100 + 64 * 100 / 50  # 128 ms, 768 ms
    run_for(rig.physics, 0.060)
    assert read(ph, port, 1, POSITION_TRAJECTORY, 4) == round(2048 - a * 60**2 / 2)
    assert read(ph, port, 1, VELOCITY_TRAJECTORY, 4) == round(-a * 60 / VEL_UNIT) == -47
    assert read(ph, port, 1, MOVING_STATUS, 1) & 0x32 == 0x32  # trapezoidal, profile ongoing
    assert read(ph, port, 1, MOVING, 1) == 1
    run_for(rig.physics, 0.340)  # 400 ms: cruising
    assert read(ph, port, 1, POSITION_TRAJECTORY, 4) == round(2048 - vmax * (400 - t1 / 2))
    assert read(ph, port, 1, VELOCITY_TRAJECTORY, 4) == -100
    run_for(rig.physics, 0.360)  # 760 ms, just before t3
    assert read(ph, port, 1, MOVING_STATUS, 1) & 0x02
    assert t3 < 780
    run_for(rig.physics, 0.020)  # 780 ms
    assert read(ph, port, 1, POSITION_TRAJECTORY, 4) == 1048
    assert read(ph, port, 1, MOVING_STATUS, 1) & 0x32 == 0x30  # done
    run_for(rig.physics, 1.5)
    assert abs(read(ph, port, 1, PRESENT_POSITION, 4) - 1048) <= 20
    assert (read(ph, port, 1, MOVING, 1), read(ph, port, 1, MOVING_STATUS, 1) & 0x01) == (0, 1)  # In-Position


def test_short_moves_are_triangular_and_the_other_profiles_rectangular_or_steps(rig) -> None:
    port, ph = rig.port, rig.ph
    arm(rig, 3, (PROFILE_VEL, 4, 100), (PROFILE_ACC, 4, 50), (GOAL_POSITION, 4, 1948))
    run_for(rig.physics, 0.020)
    assert read(ph, port, 1, MOVING_STATUS, 1) & 0x30 == 0x20  # t2 = 64 ms < t1 = 128 ms
    run_for(rig.physics, 2 * math.sqrt(100 / (50 * ACC_UNIT)) / 1000)  # 181 ms in all
    assert read(ph, port, 1, POSITION_TRAJECTORY, 4) == 1948
    assert write(ph, port, 1, PROFILE_ACC, 4, 0) == 0
    assert write(ph, port, 1, GOAL_POSITION, 4, 1648) == 0
    run_for(rig.physics, 0.100)  # rectangular: at the profile velocity at once
    assert read(ph, port, 1, MOVING_STATUS, 1) & 0x30 == 0x10
    assert read(ph, port, 1, VELOCITY_TRAJECTORY, 4) == -100
    run_for(rig.physics, 0.100)  # 64 x 300 / 100 = 192 ms
    assert read(ph, port, 1, POSITION_TRAJECTORY, 4) == 1648
    assert write(ph, port, 1, PROFILE_VEL, 4, 0) == 0
    assert write(ph, port, 1, GOAL_POSITION, 4, 1448) == 0
    run_for(rig.physics, 0.007)  # a step: the trajectory is the goal at once
    assert (read(ph, port, 1, POSITION_TRAJECTORY, 4), read(ph, port, 1, MOVING_STATUS, 1) & 0x30) == (1448, 0)


def test_time_based_profile_takes_profile_velocity_ms(rig) -> None:
    port, ph = rig.port, rig.ph
    assert write(ph, port, 1, DRIVE_MODE, 1, 0x04) == 0  # time-based profile
    arm(rig, 3, (PROFILE_VEL, 4, 600), (PROFILE_ACC, 4, 150), (GOAL_POSITION, 4, 2048 - 500))
    run_for(rig.physics, 0.300)  # halfway: by symmetry, halfway there at the peak velocity
    assert abs(read(ph, port, 1, POSITION_TRAJECTORY, 4) - (2048 - 250)) <= 1
    assert read(ph, port, 1, VELOCITY_TRAJECTORY, 4) == round(-500 / (600 - 150) / VEL_UNIT) == -71
    run_for(rig.physics, 0.287)  # 587 ms
    assert read(ph, port, 1, MOVING_STATUS, 1) & 0x02
    run_for(rig.physics, 0.020)  # 607 ms
    assert read(ph, port, 1, POSITION_TRAJECTORY, 4) == 1548
