"""Transactions on one XM430 bus: bounded retries, status error bytes, the cycle's sync read and write.

`XM430Bus` is used from one thread only (the driver's bus thread): dynamixel-sdk busy-waits and
its port lock is a plain flag. Each transaction is retried a bounded number of times on a
timeout or a corrupt packet; a servo's error byte is raised as it is, without a retry. Any
other exception on the way (pyserial's SerialException, OSError, termios.error: an unplugged
adapter, a second program reading the port) is a `PortError` at once, after clearing the SDK's
busy flag, which it would otherwise leave set ("Port is in use!" for every later transaction).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import NoReturn, TypeVar

from dynamixel_sdk import COMM_SUCCESS, GroupSyncWrite, PacketHandler

from dtxd.drivers.base import CommError, DriverError, HardwareFault, PortError
from dtxd.drivers.xm430_port import ExclusivePortHandler, open_port
from dtxd.drivers.xm430_table import (
    ADDR_GOAL_CURRENT,
    ADDR_HARDWARE_ERROR,
    ADDR_HEALTH,
    ADDR_STATE,
    ALERT_BIT,
    HEALTH_LEN,
    PACKET_ERRORS,
    STATE_LEN,
    hardware_error_meaning,
)

R = TypeVar("R")
log = logging.getLogger(__name__)


class XM430Bus:
    """One Protocol 2.0 port and its servos: open/close, retried transactions, the counters."""

    def __init__(self, port: str, baudrate: int, ids: tuple[int, ...], retries: int) -> None:
        self.port_name = port
        self.baudrate = baudrate
        self.ids = ids
        self.retries = retries
        self._port: ExclusivePortHandler | None = None
        self._ph = PacketHandler(2.0)
        self._writer: GroupSyncWrite | None = None
        self.retried = 0  # transactions that needed a retry
        self.comm_errors = 0  # transactions that failed after all retries
        self.port_errors = 0  # transactions that the port itself failed (PortError)
        self.hardware_status: dict[int, int] = {}  # servo ID -> its Hardware Error Status, as last read

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open and lock the port (DeviceNotFound, PortInUse)."""
        self._port = open_port(self.port_name, self.baudrate)
        self._writer = GroupSyncWrite(self._port, self._ph, ADDR_GOAL_CURRENT, 2)

    def close(self) -> None:
        """Close the port; never raises (a port that is gone cannot be closed any further)."""
        port, self._port = self._port, None
        if port is not None:
            try:
                port.closePort()
            except Exception as exc:
                log.warning("closing servo port %s: %s", self.port_name, exc)

    # -- the cycle -------------------------------------------------------------------------
    def sync_read_state(self) -> list[bytes]:
        """Every servo's Torque Enable .. Present Position block, in the order of `ids`."""
        return self.transact("sync read", lambda: self._sync_read_once(ADDR_STATE, STATE_LEN))

    def sync_read_health(self) -> list[bytes]:
        """Every servo's Present Input Voltage and Present Temperature (144..146), in the order of `ids`."""
        return self.transact("health sync read", lambda: self._sync_read_once(ADDR_HEALTH, HEALTH_LEN, alert=False))

    def _sync_read_once(self, addr: int, length: int, alert: bool = True) -> list[bytes]:
        """One SYNC_READ; the status packets' error bytes are kept (GroupSyncRead drops them).

        A reply's alert bit raises the servo's HardwareFault, or with `alert` False only reads
        its Hardware Error Status into `hardware_status` (the health poll reports it, not raises it).
        """
        ids = list(self.ids)
        result = self._ph.syncReadTx(self._port, addr, length, ids, len(ids), False)
        if result != COMM_SUCCESS:
            return self._fail_comm(result, ids)
        out, alerted = [], []
        for dxl_id in ids:
            data, result, error = self._ph.readRx(self._port, dxl_id, length)
            if result != COMM_SUCCESS:
                return self._fail_comm(result, [dxl_id])
            if not alert and error & ALERT_BIT:
                alerted.append(dxl_id)
                error &= ~ALERT_BIT
            self._check_error_byte(dxl_id, error)
            out.append(bytes(data))
        for dxl_id in alerted:  # after every reply is in: a read in between would take a later servo's reply
            self.hardware_status_of(dxl_id)
        return out

    def sync_write_goal_current(self, goal: list[int]) -> None:
        """One GroupSyncWrite of Goal Current (units), in the order of `ids`."""
        self._writer.clearParam()
        for dxl_id, g in zip(self.ids, goal, strict=True):
            self._writer.addParam(dxl_id, int(g).to_bytes(2, "little", signed=True))
        self.transact("goal current sync write", self._sync_write_once)

    def _sync_write_once(self) -> None:
        result = self._writer.txPacket()
        if result != COMM_SUCCESS:
            self._fail_comm(result, list(self.ids))

    # -- single-servo transactions ---------------------------------------------------------
    def transact(self, what: str, fn: Callable[[], R]) -> R:
        """Run one bus transaction with bounded retries on timeouts and corrupt packets."""
        last = ""
        for attempt in range(self.retries + 1):
            try:
                return self._guarded(what, fn)
            except _Retry as exc:
                last = str(exc)
            except IndexError as exc:  # dynamixel-sdk on a short packet
                last = f"short packet on {self.port_name}: {exc}"
            if attempt < self.retries:
                self.retried += 1
                self._guarded(what, self._port.clearPort)
        self.comm_errors += 1
        raise CommError(f"{what} failed after {self.retries + 1} attempts: {last}")

    def _guarded(self, what: str, fn: Callable[[], R]) -> R:
        """`fn()`; an exception that is not the bus's own (a retry, a servo's error) becomes a PortError."""
        try:
            return fn()
        except (_Retry, DriverError):
            raise
        except IndexError:
            self._release()
            raise
        except Exception as exc:
            self._release()
            self.port_errors += 1
            raise PortError(f"servo port {self.port_name} failed during {what}: {_kind(exc)}: {exc}") from exc

    def _release(self) -> None:
        """Clear dynamixel-sdk's busy flag, which an exception inside a transaction leaves set."""
        if self._port is not None:
            self._port.is_using = False

    def ping(self, dxl_id: int) -> int | None:
        """The servo's model number, or None when it does not answer (one lost reply is retried)."""
        what = f"ping of servo {dxl_id}"
        for attempt in range(self.retries + 1):
            model, result, _ = self._guarded(what, lambda: self._ph.ping(self._port, dxl_id))
            if result == COMM_SUCCESS:
                return model
            if attempt < self.retries:
                self.retried += 1
                self._guarded(what, self._port.clearPort)
        return None

    def write(self, dxl_id: int, addr: int, size: int, value: int) -> None:
        writer = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx, 4: self._ph.write4ByteTxRx}[size]
        data = value & ((1 << (8 * size)) - 1)

        def once() -> None:
            result, error = writer(self._port, dxl_id, addr, data)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])
            self._check_error_byte(dxl_id, error, addr)

        self.transact(f"write of address {addr} to servo {dxl_id}", once)

    def read1(self, dxl_id: int, addr: int) -> int:
        return self.read(dxl_id, addr, 1)

    def read(self, dxl_id: int, addr: int, size: int) -> int:
        """One unsigned 1, 2 or 4-byte item of one servo."""
        reader = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx, 4: self._ph.read4ByteTxRx}[size]

        def once() -> int:
            value, result, _ = reader(self._port, dxl_id, addr)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])
            return value

        return self.transact(f"read of address {addr} from servo {dxl_id}", once)

    def read_block(self, dxl_id: int, addr: int, length: int) -> bytes:
        """`length` bytes of one servo's control table from `addr`."""

        def once() -> bytes:
            data, result, error = self._ph.readTxRx(self._port, dxl_id, addr, length)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])
            self._check_error_byte(dxl_id, error & ~ALERT_BIT)
            return bytes(data)

        return self.transact(f"read of addresses {addr}..{addr + length - 1} from servo {dxl_id}", once)

    def reboot(self, dxl_id: int) -> None:
        def once() -> None:
            result, _ = self._ph.reboot(self._port, dxl_id)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])

        self.transact(f"reboot of servo {dxl_id}", once)

    def hardware_status_of(self, dxl_id: int) -> int:
        """The servo's Hardware Error Status (70), kept in `hardware_status` too."""
        status = self.read1(dxl_id, ADDR_HARDWARE_ERROR)
        self.hardware_status[dxl_id] = status
        return status

    def check_hardware(self, dxl_id: int) -> None:
        """HardwareFault when the servo has latched a hardware error."""
        status = self.hardware_status_of(dxl_id)
        if status:
            raise HardwareFault(
                f"servo {dxl_id} on {self.port_name}: hardware error 0x{status:02x}:"
                f" {hardware_error_meaning(status)}; torque is off until it is rebooted"
            )

    def _check_error_byte(self, dxl_id: int, error: int, addr: int | None = None) -> None:
        if error & ALERT_BIT:
            self.check_hardware(dxl_id)
        number = error & 0x7F
        if number:
            where = f" writing address {addr}" if addr is not None else ""
            meaning = PACKET_ERRORS.get(number, f"error {number}")
            raise DriverError(f"servo {dxl_id} on {self.port_name}{where}: {meaning}")

    def _fail_comm(self, result: int, ids: list[int]) -> NoReturn:
        raise _Retry(f"servo {ids} on {self.port_name}: {self._ph.getTxRxResult(result)}")


def _kind(exc: Exception) -> str:
    """The exception's type as a reader knows it: SerialException, OSError, termios.error."""
    name, module = type(exc).__qualname__, type(exc).__module__
    return name if module == "builtins" or module.startswith("serial") else f"{module}.{name}"


class _Retry(Exception):
    """A transaction that may succeed when tried again (timeout, corrupt packet)."""
