"""The Dynamixel bus twin: XM430 servos answering Protocol 2.0 on a pseudo-terminal, with fault injection.

dynamixel-sdk opens the pty's path as it would open /dev/ttyUSB0. One thread parses the
instruction packets and dispatches them to the servos of `sim.dxl_servo`; `Faults` drops,
corrupts, truncates or delays their replies for tests. The world side (`torques`, `sense`) is
driven by `sim.rig.BusPhysics`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pty
import select
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from sim import dxl_protocol as p
from sim.dxl_servo import ServoTwin

log = logging.getLogger(__name__)


@dataclass
class Faults:
    """Faults to inject into the bus, for tests; each counter is used up reply by reply."""

    drop: int = 0  # replies to swallow
    corrupt: int = 0  # replies whose CRC is flipped
    truncate: int = 0  # replies cut short (the SDK's IndexError / RX_CORRUPT)
    delay: float = 0.0  # extra seconds before the next `delayed` replies
    delayed: int = 0
    removed: set[int] = field(default_factory=set)  # IDs that no longer answer at all

    def mangle(self, reply: bytes) -> bytes | None:
        """The reply as the faults leave it, or None when it is dropped."""
        if self.delayed > 0:
            self.delayed -= 1
            time.sleep(self.delay)
        if self.drop > 0:
            self.drop -= 1
            return None
        if self.corrupt > 0:
            self.corrupt -= 1
            return reply[:-1] + bytes([reply[-1] ^ 0xFF])
        if self.truncate > 0:
            self.truncate -= 1
            return reply[: len(reply) // 2]
        return reply


class DxlBusTwin:
    """Servos on one pseudo-terminal, served by one thread; the world's motors behind them."""

    def __init__(self, ids: tuple[int, ...] = (1, 2), stall_torque: float = 3.0) -> None:
        check_ids(ids)
        self.servos = [ServoTwin(i, stall_torque=stall_torque) for i in ids]
        self.faults = Faults()
        self.lock = threading.RLock()
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._parser = p.PacketParser()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="dxl-twin", daemon=True)
        self.packets = 0  # instruction packets received

    def __enter__(self) -> DxlBusTwin:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def servo(self, dxl_id: int) -> ServoTwin:
        """The servo with this ID (KeyError when there is none)."""
        for s in self.servos:
            if s.dxl_id == dxl_id:
                return s
        raise KeyError(f"no servo with ID {dxl_id} on {self.port}")

    # -- the world side --------------------------------------------------------------------
    def torques(self, velocity: np.ndarray, dt: float) -> np.ndarray:
        """The torque of each joint now (N m), from the servos in construction order."""
        with self.lock:
            return np.array([s.torque(float(v), dt) for s, v in zip(self.servos, velocity, strict=False)])

    def sense(self, angle: np.ndarray, velocity: np.ndarray, torque: np.ndarray) -> None:
        """Give every servo its joint's present motor-side state."""
        with self.lock:
            for s, a, v, t in zip(self.servos, angle, velocity, torque, strict=False):
                s.sense(float(a), float(v), float(t))

    # -- the bus side ----------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.005)
            with self.lock:
                now = time.monotonic()
                for s in self.servos:
                    s.check_watchdog(now)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            for packet in self._parser.feed(data):
                self.packets += 1
                try:
                    self._dispatch(packet)
                except Exception:  # a servo that crashed would be a twin bug: say so, keep serving
                    log.exception("servo twin on %s: packet %s failed", self.port, packet)

    def _present(self, dxl_id: int) -> ServoTwin | None:
        if dxl_id in self.faults.removed:
            return None
        try:
            return self.servo(dxl_id)
        except KeyError:
            return None

    def _reply(
        self, servo: ServoTwin, error: int, params: bytes = b"", instruction: int = 0, reply_id: int | None = None
    ) -> None:
        level = servo.get("status_return_level")
        if instruction != p.PING and (level == 0 or (level == 1 and instruction != p.READ)):
            return
        time.sleep(servo.get("return_delay_time") * 2e-6)
        dxl_id = servo.dxl_id if reply_id is None else reply_id
        reply = self.faults.mangle(p.status_packet(dxl_id, error | servo.alert, params))
        if reply is not None:
            os.write(self._master, reply)

    def _dispatch(self, pk: p.Packet) -> None:
        now = time.monotonic()
        with self.lock:
            targets = self._targets(pk)
            for s in targets:
                s.heard(now)
            if not pk.crc_ok:
                if pk.dxl_id != p.BROADCAST_ID and targets:
                    self._reply(targets[0], p.ERR_CRC)
                return
            handler = _HANDLERS.get(pk.instruction)
            if handler is None:
                if pk.dxl_id != p.BROADCAST_ID and targets:
                    self._reply(targets[0], p.ERR_INSTRUCTION)
                return
            handler(self, pk)

    def _targets(self, pk: p.Packet) -> list[ServoTwin]:
        if pk.dxl_id != p.BROADCAST_ID:
            s = self._present(pk.dxl_id)
            return [s] if s else []
        if pk.instruction in (p.SYNC_READ, p.BULK_READ):
            ids = _listed_ids(pk)
            return [s for s in (self._present(i) for i in ids) if s]
        return [s for s in self.servos if s.dxl_id not in self.faults.removed]

    def _ping(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            info = s.get("model_number").to_bytes(2, "little") + bytes([s.get("firmware_version")])
            self._reply(s, 0, info, p.PING)

    def _read(self, pk: p.Packet) -> None:
        s = self._present(pk.dxl_id)
        if s is None or len(pk.params) != 4:
            return
        addr, length = int.from_bytes(pk.params[:2], "little"), int.from_bytes(pk.params[2:4], "little")
        error, data = s.read(addr, length)
        self._reply(s, error, data, p.READ)

    def _write(self, pk: p.Packet) -> None:
        addr, data = int.from_bytes(pk.params[:2], "little"), pk.params[2:]
        for s in self._targets(pk):
            error = s.write(addr, data)
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, error, b"", p.WRITE)

    def _sync_read(self, pk: p.Packet) -> None:
        addr, length = int.from_bytes(pk.params[:2], "little"), int.from_bytes(pk.params[2:4], "little")
        for dxl_id in pk.params[4:]:
            s = self._present(dxl_id)
            if s is not None:
                error, data = s.read(addr, length)
                self._reply(s, error, data, p.READ)

    def _sync_write(self, pk: p.Packet) -> None:
        addr, length = int.from_bytes(pk.params[:2], "little"), int.from_bytes(pk.params[2:4], "little")
        body = pk.params[4:]
        for i in range(0, len(body) - length, length + 1):
            s = self._present(body[i])
            if s is not None:
                s.write(addr, body[i + 1 : i + 1 + length])

    def _bulk_read(self, pk: p.Packet) -> None:
        for i in range(0, len(pk.params) - 4, 5):
            s = self._present(pk.params[i])
            if s is not None:
                addr = int.from_bytes(pk.params[i + 1 : i + 3], "little")
                error, data = s.read(addr, int.from_bytes(pk.params[i + 3 : i + 5], "little"))
                self._reply(s, error, data, p.READ)

    def _reboot(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            # The status goes out as the reboot starts (alert bit still set); the RAM is reset
            # before it is sent, so whoever reads the reply finds the servo already rebooted.
            alert = s.alert
            s.reset_ram()
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, alert, b"", p.REBOOT)

    def _factory_reset(self, pk: p.Packet) -> None:
        option = pk.params[0] if pk.params else 0xFF
        for s in self._targets(pk):
            if s.get("torque_enable"):
                self._reply(s, p.ERR_ACCESS, b"", p.FACTORY_RESET)
                continue
            keep = {"id": s.get("id"), "baud_rate": s.get("baud_rate")}
            s.reset_ram(eeprom=True)
            if option in (0x01, 0x02):
                s.set("id", keep["id"])
            if option == 0x02:
                s.set("baud_rate", keep["baud_rate"])
            # Reset first, as for REBOOT, but answer under the ID the command was sent to.
            self._reply(s, 0, b"", p.FACTORY_RESET, reply_id=keep["id"])


def check_ids(ids: tuple[int, ...] | list[int]) -> None:
    """Servo IDs a bus can hold: at least one, distinct, each 0..252 (253.. are reserved)."""
    if not ids:
        raise ValueError("no servo IDs given")
    bad = sorted({i for i in ids if not 0 <= i <= 252})
    if bad:
        raise ValueError(f"servo IDs must be 0..252, got {', '.join(map(str, bad))}")
    twice = sorted({i for i in ids if list(ids).count(i) > 1})
    if twice:
        raise ValueError(f"servo IDs must be distinct, {', '.join(map(str, twice))} given twice")


def _listed_ids(pk: p.Packet) -> list[int]:
    if pk.instruction == p.SYNC_READ:
        return list(pk.params[4:])
    return [pk.params[i] for i in range(0, len(pk.params) - 4, 5)]


_HANDLERS = {
    p.PING: DxlBusTwin._ping,
    p.READ: DxlBusTwin._read,
    p.WRITE: DxlBusTwin._write,
    p.SYNC_READ: DxlBusTwin._sync_read,
    p.SYNC_WRITE: DxlBusTwin._sync_write,
    p.BULK_READ: DxlBusTwin._bulk_read,
    p.REBOOT: DxlBusTwin._reboot,
    p.FACTORY_RESET: DxlBusTwin._factory_reset,
}
