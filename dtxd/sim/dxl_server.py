"""The servo bus twin's pty server: Protocol 2.0 instruction packets in, status packets out.

`BusServer` reads the pty's master side, parses instruction packets (`sim.dxl_protocol`) and
runs them on the servos' control tables (`sim.dxl_servo`) in the bus's shared memory
(`sim.dxl_shared`). A servo hears a packet only when the line speed the client set on the pty
(termios) is its Baud Rate (8), as on a real bus. `DxlBusTwin` runs it in a process of its own
(`python -m dtxd.sim.dxl_server`, so the daemon's Python load cannot delay a reply) or in a thread.
The server owns the pty: unplugging the adapter (`SharedBus.link`) closes it, so that whoever has
it open gets I/O errors and its path goes away, and plugging it back opens a new one behind the
same path. The servos stay powered meanwhile: their Bus Watchdog goes on timing.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import pty
import select
import signal
import struct
import sys
import termios
import time
import tty
from collections.abc import Callable

from dtxd.sim import dxl_protocol as p
from dtxd.sim.dxl_servo import ServoTwin
from dtxd.sim.dxl_shared import PRIORITIES, Faults, SharedBus
from dtxd.sim.dxl_table import BAUD_RATES

log = logging.getLogger(__name__)
TCGETS2, TCSETS2 = 0x802C542A, 0x402C542B  # Linux: struct termios2, whose c_i/c_ospeed are bit/s
CBAUD, BOTHER = 0o10017, 0o10000
TICK = 0.005  # s: the watchdog's resolution when the bus is quiet


def line_speed(fd: int) -> int:
    """The bit rate the client set on the pty (any rate, custom ones too), from termios."""
    try:
        buf = bytearray(44)
        fcntl.ioctl(fd, TCGETS2, buf)
        return struct.unpack_from("<I", buf, 40)[0]  # c_ospeed
    except OSError:
        speed = termios.tcgetattr(fd)[5]
        return next((int(n[1:]) for n in dir(termios) if n.startswith("B") and getattr(termios, n) == speed), 0)


def set_line_speed(fd: int, bps: int) -> None:
    """Set the pty's line speed, as a client's tcsetattr would (custom rates such as 4.5 Mbit/s too)."""
    buf = bytearray(44)
    fcntl.ioctl(fd, TCGETS2, buf)
    cflag = struct.unpack_from("<I", buf, 8)[0]
    struct.pack_into("<I", buf, 8, (cflag & ~CBAUD) | BOTHER)
    struct.pack_into("<II", buf, 36, bps, bps)
    fcntl.ioctl(fd, TCSETS2, bytes(buf))


def open_pty(bps: int) -> tuple[int, int]:
    """A raw pseudo-terminal at `bps`: (master, slave) file descriptors."""
    master, slave = pty.openpty()
    tty.setraw(slave)
    # A client that never sets a speed (a raw file descriptor) finds the servos' own rate.
    set_line_speed(slave, bps)
    return master, slave


def point_link(link: str, slave: int) -> None:
    """Make the stable port path `link` point at the pty `slave` (as udev's /dev/serial/by-id links do)."""
    tmp = f"{link}.new"
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    os.symlink(os.ttyname(slave), tmp)
    os.replace(tmp, link)


def raise_priority(kind: str) -> str:
    """Raise the calling thread's scheduling priority; returns what it got ("none" when refused).

    "auto" tries SCHED_FIFO 10, then nice -10: a woken server then runs before the CPU burners
    and the daemon's threads. Without CAP_SYS_NICE (or an rtprio/nice rlimit) it stays as it was.
    """
    if kind not in (*PRIORITIES, "auto"):
        raise ValueError(f"priority must be auto or one of {', '.join(PRIORITIES)}, got {kind!r}")
    for attempt in ("fifo", "nice") if kind == "auto" else (kind,):
        try:
            if attempt == "fifo":
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            elif attempt == "nice":
                os.setpriority(os.PRIO_PROCESS, 0, -10)
            return attempt
        except OSError:
            continue
    return "none"


class BusServer:
    """Servos on one pseudo-terminal: reads instruction packets and answers them."""

    def __init__(self, shared: SharedBus, master: int, slave: int, link: str = "") -> None:
        self.shared = shared
        self.link = link  # the stable path of the port (a symlink to the pty), "" when none
        self.servos = [ServoTwin(shared.tables[i], shared.sensors[i], shared.lock) for i in range(shared.n_servos)]
        self.faults = Faults(shared)
        self._master, self._slave = master, slave
        self._parser = p.PacketParser()
        self._registered: dict[int, tuple[int, bytes]] = {}  # REG_WRITE per servo index: (addr, data)
        self._speed = 0
        self._outbox: list[bytes] | None = None  # the replies to the packet being answered
        self._handlers: dict[int, Callable[[p.Packet], None]] = {
            p.PING: self._ping,
            p.READ: self._read,
            p.WRITE: self._write,
            p.REG_WRITE: self._reg_write,
            p.ACTION: self._action,
            p.FACTORY_RESET: self._factory_reset,
            p.REBOOT: self._reboot,
            p.CLEAR: self._clear,
            p.SYNC_READ: self._sync_read,
            p.SYNC_WRITE: self._sync_write,
            p.BULK_READ: self._bulk_read,
            p.BULK_WRITE: self._bulk_write,
            p.FAST_SYNC_READ: self._fast_read,
            p.FAST_BULK_READ: self._fast_read,
        }

    def serve(self, parent: int | None = None) -> None:
        """Answer packets until the stop flag is set (or, in a process of its own, the parent died)."""
        try:
            self._serve(parent)
        finally:
            self._close_pty()

    def _serve(self, parent: int | None) -> None:
        merged = 0.0
        while not self.shared.stop:
            self._follow_link()
            if self._master < 0:  # unplugged: nothing to hear, but the servos' watchdogs go on
                ready = []
                time.sleep(TICK)
            else:
                ready, _, _ = select.select([self._master], [], [], TICK)
            now = time.monotonic()
            with self.shared.lock:
                for s in self.servos:
                    s.check_watchdog(now)
                if now - merged > 0.05:  # take in faults the world side found even if nobody reads
                    merged = now
                    for s in self.servos:
                        s.merge()
            if parent is not None and os.getppid() != parent:
                return
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            self._speed = line_speed(self._slave)
            for packet in self._parser.feed(data):
                self.shared.count_packet()
                try:
                    self._dispatch(packet)
                except Exception:  # a servo that crashed would be a twin bug: say so, keep serving
                    log.exception("servo twin: packet %s failed", packet)

    # -- the adapter -----------------------------------------------------------------------
    def _follow_link(self) -> None:
        """Act on what the owner asked of the adapter: unplug (close the pty) or replug (a new one)."""
        asked = self.shared.link
        if asked == "unplug":
            self._close_pty()
            if self.link:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.link)
            self.shared.link = "unplugged"
        elif asked == "replug":
            with self.shared.lock:
                bps = BAUD_RATES.get(self.servos[0].get("baud_rate"), 1_000_000)
            self._master, self._slave = open_pty(bps)
            self._parser = p.PacketParser()  # a half packet from before the unplug is gone with the line
            if self.link:
                point_link(self.link, self._slave)
            self.shared.link = "plugged"

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    # -- addressing ------------------------------------------------------------------------
    def _present_all(self, dxl_id: int) -> list[ServoTwin]:
        """The servos with this ID that hear the bus now: plugged in, not removed, at the line's baud rate.

        More than one when servos share an ID (factory-new ones are all ID 1): each of them acts
        on a packet for it, and their replies collide (`_flush`).
        """
        if dxl_id in self.faults.removed:
            return []
        return [
            s
            for s in self.servos
            if s.dxl_id == dxl_id and s.plugged and BAUD_RATES.get(s.get("baud_rate")) == self._speed
        ]

    def _present(self, dxl_id: int) -> ServoTwin | None:
        """The first servo with this ID that hears the bus now, None when none does."""
        return next(iter(self._present_all(dxl_id)), None)

    def _targets(self, pk: p.Packet) -> list[ServoTwin]:
        if pk.dxl_id != p.BROADCAST_ID:
            return self._present_all(pk.dxl_id)
        if pk.instruction in _READS:
            return [s for i, _, _ in _listed(pk) for s in self._present_all(i)]
        return [s for s in self.servos if s in self._present_all(s.dxl_id)]

    def _dispatch(self, pk: p.Packet) -> None:
        self._outbox = []
        try:
            self._dispatch_locked(pk)
        finally:
            self._flush()

    def _flush(self) -> None:
        """Write the replies to one packet; those of servos that share an ID collide on the line.

        Two servos at one ID answer at the same moment (same Return Delay Time): on the
        half-duplex line the bytes a client reads are the two replies' bits ANDed (a driven
        low wins), with a broken CRC. dynamixel-sdk sees a corrupt packet, as on a real bus.
        """
        outbox, self._outbox = self._outbox or [], None
        by_id: dict[int, list[bytes]] = {}
        for reply in outbox:
            by_id.setdefault(_reply_id(reply), []).append(reply)
        for reply in outbox:
            same = by_id[_reply_id(reply)]
            if len(same) == 1:
                os.write(self._master, reply)
            elif reply is same[0]:
                os.write(self._master, _collide(same))

    def _dispatch_locked(self, pk: p.Packet) -> None:
        with self.shared.lock:
            targets = self._targets(pk)
            now = time.monotonic()
            for s in targets:
                s.heard(now)
            unicast = pk.dxl_id != p.BROADCAST_ID and targets
            if not pk.crc_ok:
                if unicast:
                    self._reply(targets[0], p.ERR_CRC)
                return
            handler = self._handlers.get(pk.instruction)
            if handler is None:
                if unicast:
                    self._reply(targets[0], p.ERR_INSTRUCTION)
                return
            handler(pk)

    # -- replies ---------------------------------------------------------------------------
    def _answers(self, s: ServoTwin, instruction: int) -> bool:
        level = s.get("status_return_level")
        return instruction == p.PING or level == 2 or (level == 1 and instruction in _READ_REPLIES)

    def _send(self, s: ServoTwin, packet: bytes) -> None:
        delay = s.get("return_delay_time") * 2e-6
        reply, extra = self.faults.mangle(packet)
        if delay + extra > 0:
            time.sleep(delay + extra)
        if reply is not None:
            if self._outbox is None:
                os.write(self._master, reply)
            else:  # written once the packet is done: `_flush`
                self._outbox.append(reply)

    def _reply(self, s: ServoTwin, error: int, params: bytes = b"", instruction: int = 0, reply_id: int = -1) -> None:
        if self._answers(s, instruction):
            self._send(s, p.status_packet(s.dxl_id if reply_id < 0 else reply_id, error | s.alert, params))

    def _read_one(self, s: ServoTwin, addr: int, length: int) -> tuple[int, bytes]:
        with s.writing():
            s.merge()
            return s.read(addr, length)

    # -- instructions ----------------------------------------------------------------------
    def _ping(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            info = s.get("model_number").to_bytes(2, "little") + bytes([s.get("firmware_version")])
            self._reply(s, 0, info, p.PING)

    def _read(self, pk: p.Packet) -> None:
        for s in self._targets(pk) if len(pk.params) == 4 else ():
            addr, length = struct.unpack("<HH", pk.params)
            self._reply(s, *self._read_one(s, addr, length), p.READ)

    def _write(self, pk: p.Packet) -> None:
        if len(pk.params) < 2:
            return
        addr, data = int.from_bytes(pk.params[:2], "little"), pk.params[2:]
        for s in self._targets(pk):
            error = s.write(addr, data)
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, error, b"", p.WRITE, reply_id=pk.dxl_id)  # under the ID it was sent to

    def _reg_write(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            self._registered[self.servos.index(s)] = (int.from_bytes(pk.params[:2], "little"), pk.params[2:])
            s.set("registered_instruction", 1)
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, 0, b"", p.REG_WRITE)

    def _action(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            registered = self._registered.pop(self.servos.index(s), None)
            error = s.write(*registered) if registered else p.ERR_INSTRUCTION
            s.set("registered_instruction", 0)
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, error, b"", p.ACTION)

    def _reboot(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            # The status goes out as the reboot starts (alert bit still set); the RAM is reset
            # before it is sent, so whoever reads the reply finds the servo already rebooted.
            alert = s.alert
            s.reset_ram()
            self._registered.pop(self.servos.index(s), None)
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, alert, b"", p.REBOOT)

    def _factory_reset(self, pk: p.Packet) -> None:
        option = pk.params[0] if pk.params else 0xFF
        if pk.dxl_id == p.BROADCAST_ID and option == 0xFF:
            return  # firmware 42 and later ignore a broadcast "reset all"
        for s in self._targets(pk):
            if s.get("torque_enable"):
                self._reply(s, p.ERR_ACCESS, b"", p.FACTORY_RESET)
                continue
            s.factory_reset(option)
            # Reset first, as for REBOOT, but answer under the ID the command was sent to.
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, 0, b"", p.FACTORY_RESET, reply_id=pk.dxl_id)

    def _clear(self, pk: p.Packet) -> None:
        for s in self._targets(pk):
            with s.writing():
                s.merge()
                error = s.clear(pk.params)
            if pk.dxl_id != p.BROADCAST_ID:
                self._reply(s, error, b"", p.CLEAR)

    def _sync_read(self, pk: p.Packet) -> None:
        for dxl_id, addr, length in _listed(pk):
            for s in self._present_all(dxl_id):
                self._reply(s, *self._read_one(s, addr, length), p.READ)

    _bulk_read = _sync_read

    def _sync_write(self, pk: p.Packet) -> None:
        addr, length = struct.unpack("<HH", pk.params[:4])
        body = pk.params[4:]
        for i in range(0, len(body) - length, length + 1):
            for s in self._present_all(body[i]):
                s.write(addr, body[i + 1 : i + 1 + length])

    def _bulk_write(self, pk: p.Packet) -> None:
        i = 0
        while i + 5 <= len(pk.params):
            dxl_id, addr, length = pk.params[i], *struct.unpack("<HH", pk.params[i + 1 : i + 5])
            data = pk.params[i + 5 : i + 5 + length]
            i += 5 + length
            for s in self._present_all(dxl_id) if len(data) == length else ():
                s.write(addr, data)

    def _fast_read(self, pk: p.Packet) -> None:
        """FAST_SYNC_READ / FAST_BULK_READ: every listed servo's block in one status packet."""
        listed = _listed(pk)
        blocks: list[tuple[int, int, bytes]] = []
        for dxl_id, addr, length in listed:
            s = self._present(dxl_id)
            if s is None or not self._answers(s, p.READ):
                break  # the next servo waits for this one's block, which never comes
            error, data = self._read_one(s, addr, length)
            blocks.append((error | s.alert, dxl_id, data.ljust(length, b"\0")))
        if blocks:
            first = self._present(blocks[0][1])
            self._send(first, p.fast_status_packet(blocks, [n for _, _, n in listed]))


def _listed(pk: p.Packet) -> list[tuple[int, int, int]]:
    """(ID, address, length) of each servo a sync or bulk read (fast or not) asks, in order."""
    if pk.instruction in (p.SYNC_READ, p.FAST_SYNC_READ):
        if len(pk.params) < 4:
            return []
        addr, length = struct.unpack("<HH", pk.params[:4])
        return [(dxl_id, addr, length) for dxl_id in pk.params[4:]]
    return [(pk.params[i], *struct.unpack("<HH", pk.params[i + 1 : i + 5])) for i in range(0, len(pk.params) - 4, 5)]


def _reply_id(reply: bytes) -> int:
    """The ID a status packet comes from (-1 for a fragment too short to have one)."""
    return reply[4] if len(reply) > 4 else -1


def _collide(replies: list[bytes]) -> bytes:
    """What a client reads when these replies go out at once: their bytes ANDed, the CRC broken."""
    out = bytearray(b"\xff" * max(len(r) for r in replies))
    for r in replies:
        for k, b in enumerate(r):
            out[k] &= b
    out[-1] ^= 0x5A
    return bytes(out)


_READS = (p.SYNC_READ, p.BULK_READ, p.FAST_SYNC_READ, p.FAST_BULK_READ)
_READ_REPLIES = (p.READ, *_READS)  # what Status Return Level 1 still answers


def main(argv: list[str]) -> int:
    """The server process's entry point: `python -m dtxd.sim.dxl_server FD MASTER SLAVE N PARENT PRIORITY [LINK]`."""
    # Ctrl-C reaches the whole process group: the parent stops this server once it has turned
    # the torque off, so the server must not die first and leave that write unanswered.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    fd, master, slave, n, parent = (int(a) for a in argv[:5])
    shared = SharedBus(fd, n)
    shared.priority = raise_priority(argv[5])
    shared.ready = True
    BusServer(shared, master, slave, argv[6] if len(argv) > 6 else "").serve(parent=parent)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
