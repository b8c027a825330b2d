"""Issue 13 on the wire: the servo twin answers a user's Protocol 2.0 script as an XM430-W210 does.

Every test talks to the twin on its pty through dynamixel-sdk's own classes (PortHandler,
PacketHandler, GroupBulkWrite, GroupBulkRead, GroupSyncRead and its fast variant), as a user's
script would: bulk write, indirect addressing, fast sync/bulk read, CLEAR, REG_WRITE/ACTION and
the baud rate. Motion (modes, overload, profiles) is in test_dxl_twin_motion.py.
"""

from __future__ import annotations

import math

import pytest
from dynamixel_sdk import (
    BROADCAST_ID,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupBulkWrite,
    GroupSyncRead,
)

from dtxd.drivers.xm430_port import SCAN_BAUDRATES, scan
from tests.support.dxl_sdk import pulses, read, twin_rig, write

ADDR_BAUD, ADDR_MODE, ADDR_TORQUE, ADDR_LED, ADDR_HW_ERROR = 8, 11, 64, 65, 70
ADDR_REGISTERED, ADDR_GOAL_POSITION, ADDR_MOVING = 69, 116, 122
ADDR_CURRENT, ADDR_POSITION = 126, 132
ACCESS, DATA_RANGE, DATA_LENGTH, DATA_LIMIT, RESULT_FAIL = 7, 4, 5, 6, 1


@pytest.fixture
def rig():
    with twin_rig() as r:
        yield r


# -- item 1: BULK_WRITE ---------------------------------------------------------------------
def test_bulk_write_sets_goal_position_and_led_and_the_servo_moves(rig) -> None:
    physics, port, ph = rig.physics, rig.port, rig.ph
    assert write(ph, port, 1, ADDR_TORQUE, 1, 1) == 0
    writer = GroupBulkWrite(port, ph)
    assert writer.addParam(1, ADDR_GOAL_POSITION, 4, list((2600).to_bytes(4, "little")))
    assert writer.addParam(2, ADDR_LED, 1, [1])
    assert writer.txPacket() == COMM_SUCCESS
    reader = GroupBulkRead(port, ph)
    reader.addParam(1, ADDR_GOAL_POSITION, 4)
    reader.addParam(2, ADDR_LED, 1)
    assert reader.txRxPacket() == COMM_SUCCESS
    assert (reader.getData(1, ADDR_GOAL_POSITION, 4), reader.getData(2, ADDR_LED, 1)) == (2600, 1)
    physics.advance(600)  # 1 s
    assert abs(read(ph, port, 1, ADDR_POSITION, 4) - 2600) < 20


# -- item 2: Indirect Address / Indirect Data ------------------------------------------------
def test_group_sync_read_of_indirect_data_gathers_scattered_items(rig) -> None:
    _, physics, world, port, ph = rig
    world.reset(angle=(0.5, -0.3))
    physics.sense()
    # Indirect Data 1-4: Present Position, 5: Moving, 6-7: Present Current, 8: Hardware Error.
    targets = [132, 133, 134, 135, ADDR_MOVING, 126, 127, ADDR_HW_ERROR]
    for dxl_id in (1, 2):
        for n, target in enumerate(targets):
            assert write(ph, port, dxl_id, 168 + 2 * n, 2, target) == 0
    group = GroupSyncRead(port, ph, 224, len(targets))
    for dxl_id in (1, 2):
        group.addParam(dxl_id)
    assert group.txRxPacket() == COMM_SUCCESS
    assert [group.getData(i, 224, 4) for i in (1, 2)] == [pulses(0.5), pulses(-0.3)] == [2374, 1852]
    assert [group.getData(i, 224, 4) for i in (1, 2)] == [read(ph, port, i, ADDR_POSITION, 4) for i in (1, 2)]
    assert [group.getData(i, 228, 1) for i in (1, 2)] == [0, 0]  # Moving
    assert group.fastSyncRead() == COMM_SUCCESS  # and the fast variant of the same read
    assert [group.getData(i, 224, 4) for i in (1, 2)] == [2374, 1852]


def test_writes_through_indirect_data_reach_their_targets(rig) -> None:
    port, ph = rig.port, rig.ph
    # Indirect Address 29-32 (578..) point at Goal Position 116-119, 33 (586) at LED.
    for n, target in enumerate([116, 117, 118, 119, ADDR_LED]):
        assert write(ph, port, 1, 578 + 2 * n, 2, target) == 0
    assert write(ph, port, 1, 634, 4, 2300) == 0  # Indirect Data 29-32
    assert write(ph, port, 1, 638, 1, 1) == 0  # Indirect Data 33
    assert read(ph, port, 1, ADDR_GOAL_POSITION, 4) == 2300
    assert read(ph, port, 1, ADDR_LED, 1) == 1
    assert read(ph, port, 1, 634, 4) == 2300


def test_indirect_data_keeps_the_rules_of_its_target(rig) -> None:
    _, _, _, port, ph = rig
    assert write(ph, port, 1, 168, 2, ADDR_POSITION) == 0
    assert write(ph, port, 1, 224, 1, 5) == ACCESS  # Present Position is read-only
    assert write(ph, port, 1, 170, 2, 20) == DATA_RANGE  # Homing Offset: EEPROM, not allowed
    assert write(ph, port, 1, 170, 2, 662) == DATA_RANGE  # beyond the table
    assert write(ph, port, 1, 170, 2, ADDR_GOAL_POSITION) == 0
    assert write(ph, port, 1, 225, 1, 7) == DATA_LENGTH  # 1 byte of a 4-byte item
    for n, target in enumerate([116, 117, 118, 119]):
        assert write(ph, port, 1, 170 + 2 * n, 2, target) == 0
    assert write(ph, port, 1, 225, 4, 5000) == DATA_LIMIT  # beyond Max Position Limit in mode 3


# -- item 3: FAST_SYNC_READ and FAST_BULK_READ -----------------------------------------------
def test_fast_sync_read_gives_what_a_sync_read_gives(rig) -> None:
    _, physics, world, port, ph = rig
    world.reset(angle=(0.5, -0.3), velocity=(1.0, -2.0))
    physics.sense()
    group = GroupSyncRead(port, ph, ADDR_CURRENT, 10)  # Present Current, Velocity, Position
    for dxl_id in (1, 2):
        group.addParam(dxl_id)
    assert group.fastSyncRead() == COMM_SUCCESS
    fast = [(group.getData(i, 128, 4), group.getData(i, ADDR_POSITION, 4)) for i in (1, 2)]
    assert group.txRxPacket() == COMM_SUCCESS
    assert fast == [(group.getData(i, 128, 4), group.getData(i, ADDR_POSITION, 4)) for i in (1, 2)]
    assert fast == [(42, 2374), ((-83) & 0xFFFFFFFF, 1852)]  # 1.0 and -2.0 rad/s in 0.229 rpm


def test_fast_bulk_read_gives_each_servo_its_own_item(rig) -> None:
    _, physics, world, port, ph = rig
    world.reset(angle=(0.5, -0.3))
    physics.sense()
    group = GroupBulkRead(port, ph)
    group.addParam(1, ADDR_POSITION, 4)
    group.addParam(2, 0, 3)  # Model Number and Model Information's first byte
    assert group.fastBulkRead() == COMM_SUCCESS
    assert (group.getData(1, ADDR_POSITION, 4), group.getData(2, 0, 2)) == (2374, 1030)


def test_fast_sync_read_reply_is_one_status_packet_with_a_crc_per_servo(rig) -> None:
    bus, _, _, port, ph = rig
    bus.servo(2).raise_hardware_error(1 << 5)  # the alert bit rides in servo 2's block
    assert ph.syncReadTx(port, ADDR_POSITION, 4, [1, 2], 2, True) == COMM_SUCCESS
    port.setPacketTimeoutMillis(1000)  # the format is under test here, not the time
    raw = []
    while len(raw) < 24 and not port.isPacketTimeout():
        raw += port.readPort(24 - len(raw))
    port.is_using = False
    # Header, ID 0xFE, LEN = 1 + 2 x (4 + 4), 0x55, then per servo: error, ID, data, CRC.
    assert raw[:8] == [0xFF, 0xFF, 0xFD, 0x00, 0xFE, 17, 0, 0x55]
    assert (raw[8], raw[9], raw[10:14]) == (0x00, 1, [0x00, 0x08, 0, 0])
    assert (raw[16], raw[17], raw[18:22]) == (0x80, 2, [0x00, 0x08, 0, 0])
    # Each block's CRC covers the packet from its header to that block's data (the SDK's CRC).
    assert raw[14] | raw[15] << 8 == ph.updateCRC(0, raw, 14)
    assert raw[22] | raw[23] << 8 == ph.updateCRC(0, raw, 22)


def test_fast_sync_read_with_a_servo_missing_fails(rig) -> None:
    bus, _, _, port, ph = rig
    bus.faults.removed.add(1)
    group = GroupSyncRead(port, ph, ADDR_POSITION, 4)
    for dxl_id in (1, 2):
        group.addParam(dxl_id)
    assert group.fastSyncRead() != COMM_SUCCESS
    bus.faults.removed.clear()
    assert group.fastSyncRead() == COMM_SUCCESS


# -- item 4's CLEAR, and REG_WRITE / ACTION ---------------------------------------------------
def test_clear_brings_a_multi_turn_count_back_within_one_turn(rig) -> None:
    bus, _, _, port, ph = rig
    assert write(ph, port, 1, ADDR_MODE, 1, 4) == 0  # extended position
    bus.sense([3 * 2 * math.pi + 0.25, 0.0], [0.0, 0.0], [0.0, 0.0])  # the shaft 3 turns round
    assert read(ph, port, 1, ADDR_POSITION, 4) == 3 * 4096 + pulses(0.25) == 14499
    assert write(ph, port, 1, ADDR_TORQUE, 1, 1) == 0  # goal = present
    assert ph.clearMultiTurn(port, 1) == (COMM_SUCCESS, 0)
    assert read(ph, port, 1, ADDR_POSITION, 4) == pulses(0.25) == 2211
    assert read(ph, port, 1, ADDR_GOAL_POSITION, 4) == 2211  # the goal moved with the count
    bus.sense([3 * 2 * math.pi + 0.25, 0.0], [2.0, 0.0], [0.0, 0.0])  # turning at 2 rad/s: Moving
    assert read(ph, port, 1, ADDR_MOVING, 1) == 1
    assert ph.clearMultiTurn(port, 1) == (COMM_SUCCESS, RESULT_FAIL)


def test_reg_write_waits_for_a_broadcast_action(rig) -> None:
    _, _, _, port, ph = rig
    for dxl_id in (1, 2):
        assert ph.regWriteTxRx(port, dxl_id, ADDR_LED, 1, [1]) == (COMM_SUCCESS, 0)
    assert [(read(ph, port, i, ADDR_REGISTERED, 1), read(ph, port, i, ADDR_LED, 1)) for i in (1, 2)] == [(1, 0)] * 2
    assert ph.action(port, BROADCAST_ID) == COMM_SUCCESS  # both at once, no status packet
    assert [(read(ph, port, i, ADDR_REGISTERED, 1), read(ph, port, i, ADDR_LED, 1)) for i in (1, 2)] == [(0, 1)] * 2
    # ACTION with nothing registered: Instruction Error. The SDK's action() does not wait for
    # the status packet a unicast ACTION gets, so send it and read the status with the SDK.
    assert ph.txPacket(port, [0, 0, 0, 0, 1, 3, 0, 0x05, 0, 0]) == COMM_SUCCESS
    port.setPacketTimeout(11)
    status, result = ph.rxPacket(port, False)
    assert (result, status[4], status[8]) == (COMM_SUCCESS, 1, 2)  # ID 1, Instruction Error


# -- item 5: the baud rate -------------------------------------------------------------------
def test_servos_answer_only_at_their_own_baud_rate(rig) -> None:
    bus, _, _, port, ph = rig
    found = {}
    for baud in (9_600, 38_400, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000):
        assert port.setBaudRate(baud)
        found[baud] = [i for i in (1, 2) if ph.ping(port, i)[1] == COMM_SUCCESS]
    assert found == {b: ([1, 2] if b == 1_000_000 else []) for b in found}
    port.closePort()
    # What `dtxd scan --port` reports (a broadcast ping per rate, 0.8 s each without an answer).
    (one,) = scan([bus.port], (SCAN_BAUDRATES[0], 1_000_000))
    assert (one.baudrate, one.servos) == (1_000_000, {1: 1030, 2: 1030})
    assert port.openPort()


def test_a_baud_rate_write_takes_effect_after_its_reply(rig) -> None:
    _, _, _, port, ph = rig
    assert write(ph, port, 1, ADDR_BAUD, 1, 1) == 0  # 57,600 bit/s: the reply still comes at 1M
    assert ph.ping(port, 1)[1:] == (-3001, 0)  # COMM_RX_TIMEOUT: servo 1 has left 1 Mbit/s
    assert ph.ping(port, 2)[:2] == (1030, COMM_SUCCESS)
    assert port.setBaudRate(57_600)
    assert ph.ping(port, 1)[:2] == (1030, COMM_SUCCESS)
    assert ph.ping(port, 2)[1] != COMM_SUCCESS
    assert write(ph, port, 1, ADDR_BAUD, 1, 7) == 0  # 4.5 Mbit/s: the SDK's PortHandler lacks it,
    port.ser.baudrate = 4_500_000  # so a script sets it through pyserial
    assert ph.ping(port, 1)[:2] == (1030, COMM_SUCCESS)


def test_factory_reset_returns_a_servo_to_id_1_at_57600(rig) -> None:
    _, _, _, port, ph = rig
    assert ph.factoryReset(port, 2, 0xFF) == (COMM_SUCCESS, 0)
    assert ph.ping(port, 2)[1] != COMM_SUCCESS
    assert port.setBaudRate(57_600)
    pinged, result = ph.broadcastPing(port)
    assert (result, sorted(pinged)) == (COMM_SUCCESS, [1])
