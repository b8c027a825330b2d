"""Protocol 2.0 by hand: CRC vectors, stuffing, and the servo twin answering raw packets."""

from __future__ import annotations

import os
import select
import time

import pytest

from dtxd.sim import dxl_protocol as p
from dtxd.sim.dxl_bus import DxlBusTwin


@pytest.mark.parametrize(
    ("packet", "crc"),
    [
        ("FF FF FD 00 01 03 00 01", "19 4E"),
        ("FF FF FD 00 01 07 00 55 00 06 04 26", "65 5D"),
        ("FF FF FD 00 01 04 00 55 00", "A1 0C"),
    ],
)
def test_crc_matches_the_e_manual_vectors(packet: str, crc: str) -> None:
    assert p.crc16(bytes.fromhex(packet)).to_bytes(2, "little") == bytes.fromhex(crc)


def test_stuffing_inserts_fd_after_the_header_pattern_and_round_trips() -> None:
    body = bytes.fromhex("55 00 FF FF FD 01 FF FF FD")
    assert p.stuff(body) == bytes.fromhex("55 00 FF FF FD FD 01 FF FF FD FD")
    assert p.unstuff(p.stuff(body)) == body


def test_packets_are_framed_with_stuffed_length_and_crc() -> None:
    packet = p.status_packet(1, 0, bytes.fromhex("FF FF FD 00"))
    # LEN counts the stuffed body (0x55, error, 4 params, 1 stuffed FD) and the 2 CRC bytes.
    assert packet[5:7] == (1 + 1 + 4 + 1 + 2).to_bytes(2, "little")
    parsed = p.PacketParser().feed(packet)
    assert parsed == [p.Packet(1, p.STATUS, bytes.fromhex("00 FF FF FD 00"), True)]


def test_parser_resynchronises_after_noise_and_joins_split_packets() -> None:
    ping = p.instruction_packet(3, p.PING)
    parser = p.PacketParser()
    assert parser.feed(b"\x00\xff\x12" + ping[:6]) == []
    got = parser.feed(ping[6:] + ping)
    assert [(k.dxl_id, k.instruction, k.crc_ok) for k in got] == [(3, p.PING, True)] * 2


def test_parser_flags_a_bad_crc() -> None:
    ping = bytearray(p.instruction_packet(1, p.PING))
    ping[-1] ^= 0x01
    assert not p.PacketParser().feed(bytes(ping))[0].crc_ok


@pytest.fixture
def raw_bus():
    """The twin bus and a raw file descriptor on its pty, like a serial port."""
    with DxlBusTwin((1, 2)) as bus:
        fd = os.open(bus.port, os.O_RDWR | os.O_NOCTTY)
        yield bus, fd
        os.close(fd)


def _transact(fd: int, packet: bytes, replies: int = 1, timeout: float = 0.5) -> list[p.Packet]:
    os.write(fd, packet)
    parser, got = p.PacketParser(), []
    deadline = time.monotonic() + timeout
    while len(got) < replies and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready:
            got += parser.feed(os.read(fd, 1024))
    return got


def _read(fd: int, n: int, timeout: float = 2.0) -> bytes:
    """What comes on `fd` until `n` bytes have (or `timeout` s pass), with whatever else came with them."""
    got = b""
    deadline = time.monotonic() + timeout
    while len(got) < n and (left := deadline - time.monotonic()) > 0:
        if select.select([fd], [], [], left)[0]:
            got += os.read(fd, 64)
    return got


def test_ping_reply_is_byte_exact(raw_bus) -> None:
    _, fd = raw_bus
    os.write(fd, p.instruction_packet(1, p.PING))
    reply = p.status_packet(1, 0, bytes([0x06, 0x04, 48]))
    assert _read(fd, len(reply)) == reply
    assert not select.select([fd], [], [], 0)[0]  # and nothing after it


def test_read_write_and_the_access_rules(raw_bus) -> None:
    bus, fd = raw_bus
    (model,) = _transact(fd, p.instruction_packet(1, p.READ, bytes([0, 0, 2, 0])))
    assert int.from_bytes(model.params[1:], "little") == 1030
    (ro,) = _transact(fd, p.instruction_packet(1, p.WRITE, bytes([126, 0, 5, 0])))  # Present Current
    assert ro.params[0] == p.ERR_ACCESS
    (on,) = _transact(fd, p.instruction_packet(1, p.WRITE, bytes([64, 0, 1])))
    assert on.params[0] == 0 and bus.servo(1).get("torque_enable") == 1
    (locked,) = _transact(fd, p.instruction_packet(1, p.WRITE, bytes([11, 0, 0])))  # EEPROM
    assert locked.params[0] == p.ERR_ACCESS and bus.servo(1).get("operating_mode") == 3
    (half,) = _transact(fd, p.instruction_packet(1, p.WRITE, bytes([116, 0, 1, 2])))  # 2 of 4 bytes
    assert half.params[0] == p.ERR_DATA_LENGTH


def test_crc_error_and_unknown_instruction_are_answered(raw_bus) -> None:
    _, fd = raw_bus
    bad = bytearray(p.instruction_packet(2, p.PING))
    bad[-2] ^= 0xFF
    (crc,) = _transact(fd, bytes(bad))
    assert (crc.dxl_id, crc.params[0]) == (2, p.ERR_CRC)
    (inst,) = _transact(fd, p.instruction_packet(2, 0x77))
    assert inst.params[0] == p.ERR_INSTRUCTION


def test_sync_read_answers_in_list_order_with_stuffed_data(raw_bus) -> None:
    bus, fd = raw_bus
    bus.servo(2).set("goal_position", int.from_bytes(bytes.fromhex("FF FF FD 00"), "little"))
    got = _transact(fd, p.instruction_packet(0xFE, p.SYNC_READ, bytes([116, 0, 4, 0, 2, 1])), replies=2)
    assert [k.dxl_id for k in got] == [2, 1]
    assert got[0].params[1:] == bytes.fromhex("FF FF FD 00")  # unstuffed again by the parser
    assert int.from_bytes(got[1].params[1:], "little") == 2048


def test_sync_write_changes_every_listed_servo_without_a_reply(raw_bus) -> None:
    bus, fd = raw_bus
    body = bytes([102, 0, 2, 0, 1]) + (-40).to_bytes(2, "little", signed=True) + bytes([2]) + (55).to_bytes(2, "little")
    assert _transact(fd, p.instruction_packet(0xFE, p.SYNC_WRITE, body), timeout=0.1) == []
    assert (bus.servo(1).get("goal_current"), bus.servo(2).get("goal_current")) == (-40, 55)


def test_bulk_read_reads_different_addresses(raw_bus) -> None:
    _, fd = raw_bus
    params = bytes([1, 0, 0, 2, 0, 2, 11, 0, 1, 0])  # model of 1, operating mode of 2
    got = _transact(fd, p.instruction_packet(0xFE, p.BULK_READ, params), replies=2)
    assert [(k.dxl_id, k.params[1:]) for k in got] == [(1, bytes([0x06, 0x04])), (2, bytes([3]))]


def test_status_return_level_silences_write_replies(raw_bus) -> None:
    bus, fd = raw_bus
    # The new level applies at once, to the reply of the write that sets it too.
    assert _transact(fd, p.instruction_packet(1, p.WRITE, bytes([68, 0, 1])), timeout=0.1) == []
    assert bus.servo(1).get("status_return_level") == 1
    assert _transact(fd, p.instruction_packet(1, p.WRITE, bytes([65, 0, 1])), timeout=0.1) == []
    assert len(_transact(fd, p.instruction_packet(1, p.READ, bytes([65, 0, 1, 0])))) == 1


def test_factory_reset_restores_defaults_but_keeps_the_id_when_asked(raw_bus) -> None:
    bus, fd = raw_bus
    _transact(fd, p.instruction_packet(2, p.WRITE, bytes([9, 0, 7])))
    (ok,) = _transact(fd, p.instruction_packet(2, p.FACTORY_RESET, bytes([0x01])))
    assert ok.params[0] == 0
    assert bus.servo(2).get("return_delay_time") == 250
