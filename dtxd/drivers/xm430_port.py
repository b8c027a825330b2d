"""The servo port: opening it locked against other processes, and scanning ports for Dynamixel servos."""

from __future__ import annotations

import errno
import logging
import os
from dataclasses import dataclass

import serial
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from dtxd.drivers import holders
from dtxd.drivers.base import DeviceNotFound

log = logging.getLogger(__name__)

DEFAULT_BAUDRATE = 1_000_000
SCAN_BAUDRATES = (57_600, 1_000_000, 115_200, 2_000_000, 3_000_000, 4_000_000, 9_600)


class PortInUse(DeviceNotFound):
    """Another process holds the servo port (its exclusive lock)."""


class ExclusivePortHandler(PortHandler):
    """dynamixel-sdk's PortHandler with the port locked against other openers.

    The lock is pyserial's `exclusive=True`: flock(LOCK_EX | LOCK_NB) on the device, advisory,
    so it holds between processes that open the port through pyserial this way (every dtxd
    driver and scan). A baud rate change reconfigures the open port instead of closing and
    reopening it, so the lock is never let go between the two.
    """

    def setupPort(self, cflag_baud: int) -> bool:
        if self.is_open:
            self.ser.baudrate = self.baudrate
        else:
            self.ser = serial.Serial(
                port=self.port_name, baudrate=self.baudrate, bytesize=serial.EIGHTBITS, timeout=0, exclusive=True
            )
            self.is_open = True
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True


def open_port(name: str, baudrate: int) -> ExclusivePortHandler:
    """Open and lock a servo port; DeviceNotFound (PortInUse when locked) names it and the reason."""
    port = ExclusivePortHandler(name)
    try:
        opened = port.setBaudRate(baudrate)
    except Exception as exc:  # also termios.error: a port that went away between open and setup
        _close_quietly(port)
        raise _open_error(name, exc) from exc
    if not opened:
        _close_quietly(port)
        raise DeviceNotFound(f"cannot open servo port {name}: unsupported baud rate {baudrate} bit/s")
    return port


def _open_error(name: str, exc: Exception) -> DeviceNotFound:
    """The error of a port that could not be opened: PortInUse when another process holds its lock."""
    code = getattr(exc, "errno", None)
    if code in (errno.EAGAIN, errno.EWOULDBLOCK):
        who = holders.named(holders.of_path(name)) or "another process"
        return PortInUse(f"servo port {name} is in use by {who} (it holds the port's lock); stop that one first")
    reason = os.strerror(code) if isinstance(code, int) else str(exc)
    hint = " (`dtxd scan` lists the serial ports and the servos on them)" if code == errno.ENOENT else ""
    return DeviceNotFound(f"cannot open servo port {name}: {reason}{hint}")


def _close_quietly(port: PortHandler) -> None:
    """Release a half-opened port (its file descriptor and lock); a failure here changes nothing."""
    try:
        if port.is_open:
            port.closePort()
    except Exception as exc:
        log.debug("closing %s after a failed open: %s", port.port_name, exc)


@dataclass(frozen=True)
class ScanResult:
    """Servos that answered a broadcast ping on one port at one baud rate."""

    port: str
    baudrate: int
    servos: dict[int, int]  # ID -> model number


def list_serial_ports() -> list[str]:
    """Serial devices the OS knows (USB adapters such as the U2D2 among them)."""
    from serial.tools import list_ports

    return sorted(p.device for p in list_ports.comports())


def scan(
    ports: list[str], baudrates: tuple[int, ...] = SCAN_BAUDRATES, *, skip_unopenable: bool = False
) -> list[ScanResult]:
    """Broadcast-ping every port at every baud rate.

    A port that cannot be opened (absent, not permitted, in use) raises DeviceNotFound naming
    it and the OS reason; with `skip_unopenable` (ports the OS listed rather than ones the user
    named) it is skipped with a warning instead.
    """
    ph = PacketHandler(2.0)
    results = []
    for name in ports:
        try:
            port = open_port(name, baudrates[0] if baudrates else DEFAULT_BAUDRATE)
        except DeviceNotFound as exc:
            if not skip_unopenable:
                raise
            log.warning("%s", exc)
            continue
        try:
            for baud in baudrates:
                if not port.setBaudRate(baud):
                    raise DeviceNotFound(f"servo port {name}: unsupported baud rate {baud} bit/s")
                found, result = ph.broadcastPing(port)
                if result == COMM_SUCCESS and found:
                    results.append(ScanResult(name, baud, {i: info[0] for i, info in found.items()}))
        finally:
            port.closePort()
    return results
