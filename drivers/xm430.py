"""Dynamixel XM430-W210-R servos on one Protocol 2.0 bus, through dynamixel-sdk, in SI units.

The driver owns the bus from one thread (dynamixel-sdk busy-waits and its port lock is a plain
flag) and the port against other processes (an exclusive flock, as pyserial's `exclusive=True`
takes it). Each control cycle is one SYNC_READ of Torque Enable .. Present Position for all
servos and one GroupSyncWrite of Goal Current. Torque is only ever turned off on servos that
this driver turned on. Addresses and units come from the ROBOTIS e-manual
(../shared/reference/dynamixel-xm430.md); they are written here and not shared with the servo
twin, so that each checks the other.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import serial
from dynamixel_sdk import COMM_SUCCESS, GroupSyncWrite, PacketHandler, PortHandler

from drivers.base import CommError, DeviceNotFound, Driver, DriverError, HardwareFault, LifecycleError, State

log = logging.getLogger(__name__)
R = TypeVar("R")

MODEL_XM430_W210 = 1030
# N m: the most any configuration may command. A third of the XM430-W210's 3.0 N m stall torque
# (12 V): this arm's 4 mm links and the drum need 0.3 N m (the paper's u_max), and a servo held
# near stall overheats and trips its overload shutdown.
TORQUE_CEILING = 1.0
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
WATCHDOG_EXPIRED = 0xFF
MODE_CURRENT = 0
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


@dataclass(frozen=True)
class XM430Config:
    """The servo bus: port, servos and the unit conversions."""

    port: str = "/dev/ttyUSB0"  # serial device of the U2D2 (or the twin's pty)
    baudrate: int = 1_000_000  # bit/s; factory-new servos talk at 57600
    ids: tuple[int, ...] = (1, 2)  # servo IDs: shoulder, elbow
    torque_constant: float = 3.0 / 2.3  # N m/A: the XM430-W210 stall ratio (3.0 N m at 2.3 A, 12 V)
    current_unit: float = 2.69e-3  # A per Goal/Present Current unit
    torque_limit: float = 0.3  # N m: commands are clamped to +-this before conversion
    zero_position: int = 2048  # Present Position that reads as 0 rad
    return_delay_time: int = 0  # 2 us units; 0 keeps the bus cycle short
    watchdog: int = 25  # Bus Watchdog, 20 ms units (500 ms): a silent master stops the arm
    retries: int = 3  # extra attempts after a timeout or a corrupt packet

    def __post_init__(self) -> None:
        if not self.ids or len(set(self.ids)) != len(self.ids) or not all(0 <= i <= 252 for i in self.ids):
            raise ValueError(f"servo ids must be distinct integers in 0..252, got {self.ids}")
        if not 1 <= self.watchdog <= 127:
            raise ValueError(f"watchdog must be 1..127 (x 20 ms), got {self.watchdog}")
        if not 0 <= self.return_delay_time <= 254:
            raise ValueError(f"return_delay_time must be 0..254 (x 2 us), got {self.return_delay_time}")
        if not 0 < self.torque_limit <= TORQUE_CEILING:  # also refuses nan
            raise ValueError(f"torque_limit must be in (0, {TORQUE_CEILING}] N m, got {self.torque_limit}")
        if self.retries < 0:
            raise ValueError("retries must be >= 0")


@dataclass(frozen=True)
class JointReading:
    """Motor-side state of every servo, in SI units, in the order of `XM430Config.ids`."""

    angle: np.ndarray  # rad
    velocity: np.ndarray  # rad/s
    torque: np.ndarray  # N m, from Present Current
    ticks: np.ndarray  # ms, each servo's Realtime Tick (wraps at 32768)


def hardware_error_meaning(status: int) -> str:
    """Hardware Error Status bits in words."""
    names = [name for bit, name in HARDWARE_ERRORS.items() if status & (1 << bit)]
    return ", ".join(names) or f"unknown bits 0x{status:02x}"


DEFAULT_BAUDRATE = 1_000_000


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
    except (serial.SerialException, OSError) as exc:
        code = exc.errno
        if code in (errno.EAGAIN, errno.EWOULDBLOCK):
            raise PortInUse(
                f"servo port {name} is in use by another process (it holds the port's lock); stop that one first"
            ) from exc
        reason = os.strerror(code) if isinstance(code, int) else str(exc)
        raise DeviceNotFound(f"cannot open servo port {name}: {reason}") from exc
    if not opened:
        raise DeviceNotFound(f"cannot open servo port {name}: unsupported baud rate {baudrate} bit/s")
    return port


class XM430Driver(Driver):
    """The servo bus as a driver: lifecycle, one cycle of read and write, reboot."""

    def __init__(self, config: XM430Config) -> None:
        super().__init__(f"xm430 {config.port}")
        self.config = config
        self._port: PortHandler | None = None
        self._ph = PacketHandler(2.0)
        self._bus: ThreadPoolExecutor | None = None
        self._writer: GroupSyncWrite | None = None
        self._armed: set[int] = set()  # servos this driver turned torque on for (and not off since)
        self._tick_base = 0.0  # s added to unwrap the 32.768 s Realtime Tick
        self._last_tick: int | None = None
        self.retried = 0  # transactions that needed a retry
        self.comm_errors = 0  # transactions that failed after all retries
        self.watchdog_expiries = 0  # reads that found the servos stopped by their watchdog
        self.torque_losses = 0  # reads that found an armed servo with Torque Enable 0

    # -- threading -------------------------------------------------------------------------
    def _on_bus(self, fn: Callable[[], R]) -> R:
        """Run `fn` on the bus thread and wait for it."""
        if self._bus is None:
            raise LifecycleError(f"{self.name}: not configured")
        return self._bus.submit(fn).result()

    async def _on_bus_async(self, fn: Callable[[], R]) -> R:
        if self._bus is None:
            raise LifecycleError(f"{self.name}: not configured")
        return await asyncio.get_running_loop().run_in_executor(self._bus, fn)

    # -- lifecycle hooks -------------------------------------------------------------------
    def _on_configure(self) -> None:
        self._bus = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xm430-bus")
        self._on_bus(self._open_and_ping)

    def _open_and_ping(self) -> None:
        cfg = self.config
        self._port = port = open_port(cfg.port, cfg.baudrate)
        missing, wrong = [], []
        for dxl_id in cfg.ids:
            for attempt in range(cfg.retries + 1):  # one lost reply is not a missing servo
                model, result, _ = self._ph.ping(port, dxl_id)
                if result == COMM_SUCCESS or attempt == cfg.retries:
                    break
                self.retried += 1
                port.clearPort()
            if result != COMM_SUCCESS:
                missing.append(dxl_id)
            elif model != MODEL_XM430_W210:
                wrong.append(f"{dxl_id} (model {model})")
        if missing or wrong:
            found = f"missing IDs {missing}" if missing else ""
            bad = f"not XM430-W210 (1030): {', '.join(wrong)}" if wrong else ""
            raise DeviceNotFound(
                f"servos on {cfg.port} at {cfg.baudrate} bit/s: {'; '.join(x for x in (found, bad) if x)}"
                " (try `dtxd scan`)"
            )
        for dxl_id in cfg.ids:
            self._check_hardware(dxl_id)

    def _on_activate(self) -> None:
        self._on_bus(self._activate)

    def _activate(self) -> None:
        cfg = self.config
        for dxl_id in cfg.ids:
            self._write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
            self._write(dxl_id, ADDR_OPERATING_MODE, 1, MODE_CURRENT)
            self._write(dxl_id, ADDR_RETURN_DELAY, 1, cfg.return_delay_time)
            self._write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)  # clears an earlier expiry
            self._write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)  # a mode change sets it to Current Limit
            self._write(dxl_id, ADDR_BUS_WATCHDOG, 1, cfg.watchdog)
        for dxl_id in cfg.ids:
            # Armed before the write: a write whose reply was lost may still have turned it on.
            self._armed.add(dxl_id)
            self._write(dxl_id, ADDR_TORQUE_ENABLE, 1, 1)
        self._writer = GroupSyncWrite(self._port, self._ph, ADDR_GOAL_CURRENT, 2)

    def _on_deactivate(self) -> None:
        self._on_bus(self._torque_off)

    def _torque_off(self) -> None:
        """Zero current and torque off on every servo this driver armed, as far as each one answers.

        Servos it did not arm are left alone: they may be another process's (a second opener
        that failed to configure must not stop the arm that the first one drives).
        """
        armed = [i for i in self.config.ids if i in self._armed]
        failures = []
        for dxl_id in armed:
            try:
                self._write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
            except DriverError as exc:
                failures.append(str(exc))
                continue
            self._armed.discard(dxl_id)
            # After a watchdog expiry the servo refuses goal writes (data range), and with
            # torque off the goal no longer matters: zero it where the servo lets us.
            with contextlib.suppress(DriverError):
                self._write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
        if failures:
            raise CommError("; ".join(failures))
        if armed:
            log.info("%s: torque off on servos %s", self.name, armed)

    def _on_close(self) -> None:
        if self._bus is None:
            return
        try:
            if self._port is not None and self._armed:
                self._on_bus(self._torque_off)
        finally:
            self._on_bus(self._close_port)
            self._bus.shutdown(wait=True)
            self._bus = None

    def _close_port(self) -> None:
        if self._port is not None:
            self._port.closePort()
            self._port = None

    # -- the cycle -------------------------------------------------------------------------
    def read(self) -> JointReading:
        """One sync read of all servos; emits and returns the reading (blocks the caller)."""
        return self._on_bus(self._read_and_emit)

    def write(self, torque: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """Clamp, convert and sync-write the torques (N m); returns the goal currents sent."""
        return self._on_bus(lambda: self._send(torque))

    async def aread(self) -> JointReading:
        """`read` without blocking the event loop."""
        return await self._on_bus_async(self._read_and_emit)

    async def awrite(self, torque: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """`write` without blocking the event loop."""
        return await self._on_bus_async(lambda: self._send(torque))

    def _require_active(self) -> None:
        if self.state is not State.ACTIVE:
            raise LifecycleError(f"{self.name}: cycle needs an active driver, it is {self.state.value}")

    def _read_and_emit(self) -> JointReading:
        self._require_active()
        raw = self._cycle_step(lambda: self._transact("sync read", self._sync_read_once))
        cfg = self.config
        off = [i for i, r in zip(cfg.ids, raw, strict=True) if i in self._armed and r[OFFSET_TORQUE] == 0]
        if off:
            self.torque_losses += 1
            reason = (
                f"{_servos(off)} on {cfg.port}: Torque Enable reads 0 though this driver turned it on"
                " (another master wrote it, or the servo lost power and rebooted); the arm is not"
                " driven until the bus is configured and activated again"
            )
            self.fail(reason)
            raise TorqueDisabled(reason)
        expired = [i for i, r in zip(cfg.ids, raw, strict=True) if r[OFFSET_WATCHDOG] == WATCHDOG_EXPIRED]
        if expired:
            self.watchdog_expiries += 1
            reason = (
                f"servos {expired} on {cfg.port}: Bus Watchdog expired (no packet for "
                f"{cfg.watchdog * 20} ms); they hold zero torque until rearm()"
            )
            self.fail(reason)
            raise WatchdogExpired(reason)
        tick = _field(raw, OFFSET_TICK, 2, signed=False)
        cur = _field(raw, OFFSET_CURRENT, 2)
        vel = _field(raw, OFFSET_VELOCITY, 4)
        pos = _field(raw, OFFSET_POSITION, 4)
        reading = JointReading(
            angle=(pos - cfg.zero_position) * (2.0 * math.pi / 4096.0),
            velocity=vel * (0.229 * 2.0 * math.pi / 60.0),
            torque=cur * cfg.current_unit * cfg.torque_constant,
            ticks=tick,
        )
        self._emit(self._device_time(int(tick[0])), reading)
        return reading

    def _device_time(self, tick: int) -> float:
        """The first servo's Realtime Tick, unwrapped, in seconds."""
        if self._last_tick is not None and tick < self._last_tick:
            self._tick_base += 32.768
        self._last_tick = tick
        return self._tick_base + tick / 1000.0

    def _sync_read_once(self) -> list[bytes]:
        """One SYNC_READ; the status packets' error bytes are kept (GroupSyncRead drops them)."""
        ids = list(self.config.ids)
        result = self._ph.syncReadTx(self._port, ADDR_STATE, STATE_LEN, ids, len(ids), False)
        if result != COMM_SUCCESS:
            return self._fail_comm(result, ids)
        out = []
        for dxl_id in ids:
            data, result, error = self._ph.readRx(self._port, dxl_id, STATE_LEN)
            if result != COMM_SUCCESS:
                return self._fail_comm(result, [dxl_id])
            self._check_error_byte(dxl_id, error)
            out.append(bytes(data))
        return out

    def _fail_comm(self, result: int, ids: list[int]):
        raise _Retry(f"servo {ids} on {self.config.port}: {self._ph.getTxRxResult(result)}")

    def _send(self, torque: np.ndarray | tuple[float, ...]) -> np.ndarray:
        self._require_active()
        cfg = self.config
        u = np.asarray(torque, dtype=float)
        if u.shape != (len(cfg.ids),) or not np.all(np.isfinite(u)):
            raise ValueError(f"torque must be {len(cfg.ids)} finite numbers, got {torque!r}")
        u = np.clip(u, -cfg.torque_limit, cfg.torque_limit)
        goal = np.round(u / cfg.torque_constant / cfg.current_unit).astype(int)
        self._writer.clearParam()
        for dxl_id, g in zip(cfg.ids, goal, strict=True):
            self._writer.addParam(dxl_id, int(g).to_bytes(2, "little", signed=True))
        self._cycle_step(lambda: self._transact("goal current sync write", self._sync_write_once))
        return goal

    def _cycle_step(self, fn: Callable[[], R]) -> R:
        """A cycle transaction; its failure (after the retries) puts the driver in ERROR."""
        try:
            return fn()
        except DriverError as exc:
            self.fail(str(exc))
            raise

    def _sync_write_once(self) -> None:
        result = self._writer.txPacket()
        if result != COMM_SUCCESS:
            self._fail_comm(result, list(self.config.ids))

    # -- single-servo transactions ---------------------------------------------------------
    def _transact(self, what: str, fn: Callable[[], R]) -> R:
        """Run one bus transaction with bounded retries on timeouts and corrupt packets."""
        last = ""
        for attempt in range(self.config.retries + 1):
            try:
                return fn()
            except _Retry as exc:
                last = str(exc)
            except IndexError as exc:  # dynamixel-sdk on a short packet
                last = f"short packet on {self.config.port}: {exc}"
            if attempt < self.config.retries:
                self.retried += 1
                self._port.clearPort()
        self.comm_errors += 1
        raise CommError(f"{what} failed after {self.config.retries + 1} attempts: {last}")

    def _write(self, dxl_id: int, addr: int, size: int, value: int) -> None:
        writer = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx, 4: self._ph.write4ByteTxRx}[size]
        data = value & ((1 << (8 * size)) - 1)

        def once() -> None:
            result, error = writer(self._port, dxl_id, addr, data)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])
            self._check_error_byte(dxl_id, error, addr)

        self._transact(f"write of address {addr} to servo {dxl_id}", once)

    def _read1(self, dxl_id: int, addr: int) -> int:
        def once() -> int:
            value, result, _ = self._ph.read1ByteTxRx(self._port, dxl_id, addr)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])
            return value

        return self._transact(f"read of address {addr} from servo {dxl_id}", once)

    def _check_error_byte(self, dxl_id: int, error: int, addr: int | None = None) -> None:
        if error & ALERT_BIT:
            self._check_hardware(dxl_id)
        number = error & 0x7F
        if number:
            where = f" writing address {addr}" if addr is not None else ""
            meaning = PACKET_ERRORS.get(number, f"error {number}")
            raise DriverError(f"servo {dxl_id} on {self.config.port}{where}: {meaning}")

    def _check_hardware(self, dxl_id: int) -> None:
        status = self._read1(dxl_id, ADDR_HARDWARE_ERROR)
        if status:
            raise HardwareFault(
                f"servo {dxl_id} on {self.config.port}: hardware error 0x{status:02x}:"
                f" {hardware_error_meaning(status)}; torque is off until it is rebooted"
            )

    # -- maintenance -----------------------------------------------------------------------
    def rearm(self) -> None:
        """After a watchdog expiry: clear and re-arm every servo's watchdog (ERROR -> ACTIVE)."""
        if self.state not in (State.ACTIVE, State.ERROR):
            raise LifecycleError(f"{self.name}: rearm needs an active driver or one in error")

        def rearm_all() -> None:
            for dxl_id in self.config.ids:
                self._write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
                self._write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
                self._write(dxl_id, ADDR_BUS_WATCHDOG, 1, self.config.watchdog)

        self._on_bus(rearm_all)
        self._state = State.ACTIVE
        self._error = None

    def reboot(self, dxl_id: int) -> None:
        """Reboot one servo (clears a hardware error); the driver returns to INACTIVE.

        The servo comes back with torque off and RAM at its defaults, so activate() again.
        """
        if dxl_id not in self.config.ids:
            raise ValueError(f"servo {dxl_id} is not on this bus ({self.config.ids})")
        if self.state is State.ACTIVE:
            self.deactivate()

        def once() -> None:
            result, _ = self._ph.reboot(self._port, dxl_id)
            if result != COMM_SUCCESS:
                self._fail_comm(result, [dxl_id])

        self._on_bus(lambda: self._transact(f"reboot of servo {dxl_id}", once))
        self._armed.discard(dxl_id)  # it comes back with torque off
        self._state = State.INACTIVE
        self._error = None


def _servos(ids: list[int]) -> str:
    return f"servo {ids[0]}" if len(ids) == 1 else f"servos {', '.join(map(str, ids))}"


def _field(replies: list[bytes], offset: int, size: int, signed: bool = True) -> np.ndarray:
    """One little-endian field out of every servo's reply."""
    return np.array([int.from_bytes(r[offset : offset + size], "little", signed=signed) for r in replies])


@dataclass(frozen=True)
class ScanResult:
    """Servos that answered a broadcast ping on one port at one baud rate."""

    port: str
    baudrate: int
    servos: dict[int, int]  # ID -> model number


SCAN_BAUDRATES = (57_600, 1_000_000, 115_200, 2_000_000, 3_000_000, 4_000_000, 9_600)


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


class PortInUse(DeviceNotFound):
    """Another process holds the servo port (its exclusive lock)."""


class WatchdogExpired(DriverError):
    """The servos stopped themselves: no packet reached them within the Bus Watchdog time."""


class TorqueDisabled(HardwareFault):
    """A servo that this driver armed reads Torque Enable 0: it no longer drives its joint."""


class _Retry(Exception):
    """A transaction that may succeed when tried again (timeout, corrupt packet)."""
