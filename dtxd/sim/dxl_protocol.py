"""Dynamixel Protocol 2.0 framing: CRC-16, byte stuffing, instruction and status packets.

Written from the ROBOTIS e-manual (see ../shared/reference/dynamixel-xm430.md), independently of
dynamixel-sdk, so that the servo twin and the SDK check each other.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
STATUS = 0x55

PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
REBOOT, CLEAR, SYNC_READ, SYNC_WRITE, BULK_READ, BULK_WRITE = 0x08, 0x10, 0x82, 0x83, 0x92, 0x93
FAST_SYNC_READ, FAST_BULK_READ = 0x8A, 0x9A

# Error numbers of the status packet's error byte (bits 0-6); bit 7 is the hardware alert.
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE = 0x01, 0x02, 0x03, 0x04
ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 0x05, 0x06, 0x07
ALERT = 0x80


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16 of Protocol 2.0 (poly 0x8005, init 0, not reflected); `crc` continues an earlier one."""
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD, so the header cannot appear inside a packet."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove the 0xFD that `stuff` inserted after every FF FF FD."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            i += 1  # skip the stuffed FD
        i += 1
    return bytes(out)


def _frame(dxl_id: int, body: bytes) -> bytes:
    stuffed = stuff(body)
    head = HEADER + bytes([dxl_id]) + (len(stuffed) + 2).to_bytes(2, "little")
    packet = head + stuffed
    return packet + crc16(packet).to_bytes(2, "little")


def instruction_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete instruction packet: header, ID, length, instruction, stuffed params, CRC."""
    return _frame(dxl_id, bytes([instruction]) + params)


def status_packet(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A complete status packet: header, ID, length, 0x55, error byte, stuffed params, CRC."""
    return _frame(dxl_id, bytes([STATUS, error]) + params)


def fast_status_packet(blocks: list[tuple[int, int, bytes]], lengths: list[int]) -> bytes:
    """The one status packet that answers FAST_SYNC_READ / FAST_BULK_READ, as far as `blocks` go.

    Each servo appends `error, ID, data, CRC` to the packet the previous one began; the packet's
    ID is 0xFE and its LEN counts the blocks of all servos asked (data `lengths`, + 4 bytes each).
    A block's CRC runs over the packet from its header up to that block's data, so the last one
    is the packet's CRC. The packet is not byte-stuffed: the SDK reads it without unstuffing.
    Fewer blocks than the first servo announced (a servo missing) leave the packet short.
    """
    length = 1 + sum(n + 4 for n in lengths)  # INST, then the blocks; the last CRC is the packet's
    out = bytearray(HEADER + bytes([BROADCAST_ID]) + length.to_bytes(2, "little") + bytes([STATUS]))
    crc = crc16(out)
    for error, dxl_id, data in blocks:
        part = bytes([error, dxl_id]) + data
        crc = crc16(part, crc)
        out += part + crc.to_bytes(2, "little")
        crc = crc16(out[-2:], crc)
    return bytes(out)


@dataclass(frozen=True)
class Packet:
    """A received packet after unstuffing: ID, instruction, params, and whether the CRC held."""

    dxl_id: int
    instruction: int
    params: bytes
    crc_ok: bool


class PacketParser:
    """Splits a byte stream into packets, resynchronising on the header after noise."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        """Add received bytes; return every complete packet now in the buffer."""
        self._buf += data
        packets = []
        while True:
            start = self._buf.find(HEADER)
            if start < 0:
                del self._buf[: max(0, len(self._buf) - 3)]  # keep a possible partial header
                return packets
            del self._buf[:start]
            if len(self._buf) < 7:
                return packets
            length = int.from_bytes(self._buf[5:7], "little")
            total = 7 + length
            if len(self._buf) < total:
                return packets
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            if length < 3:
                continue
            crc_ok = crc16(raw[:-2]) == int.from_bytes(raw[-2:], "little")
            body = unstuff(raw[7:-2])
            packets.append(Packet(raw[4], body[0], body[1:], crc_ok))
