"""The servo bus twin's shared memory: control tables, the world side's sensor blocks, faults, one lock.

The pty server (`sim.dxl_server`) may run in a process of its own, so that the daemon's Python
load cannot delay a reply. Everything both sides touch therefore lives in one memfd mapping:

- a header: stop and ready flags, the packet counter, the injected faults and the link state
  (the USB adapter plugged in or not);
- per servo, its control table (plus a private area: the realtime-tick origin, the watchdog's
  last packet, the multi-turn offset, a goal-write counter) behind a sequence counter;
- per servo, a sensor block the world side writes (present state, trajectory, faults found).

The server and whoever calls `ServoTwin.set` from outside hold `BusLock`; the world side never
takes it. It reads a table and writes its sensor block through sequence counters instead
(`SeqBlock`), so a daemon thread that loses the GIL mid-update cannot stall the server.
"""

from __future__ import annotations

import fcntl
import mmap
import os
import struct
import threading
import weakref
from collections.abc import Iterator, MutableSet

from dtxd.sim.dxl_table import TABLE_SIZE

HEADER_SIZE = 128
_STOP, _READY, _PACKETS = 0, 4, 8  # u32, u32, u64
_FAULT_COUNTERS = {"drop": 16, "corrupt": 20, "truncate": 24, "delayed": 28}  # u32 each
_DELAY, _REMOVED = 32, 40  # f64; 32-byte bitmap of IDs that no longer answer
_PRIORITY = 72  # u32: the scheduling the server got (an index into PRIORITIES), for the benchmark
PRIORITIES = ("none", "nice", "fifo")
_LINK = 76  # u32: the adapter's state, one of LINK_STATES (the owner asks, the server acts and answers)
LINK_STATES = ("plugged", "unplug", "unplugged", "replug")  # asked: unplug, replug; done: unplugged, plugged

# Private area after each table: realtime-tick origin and last heard packet (f64, monotonic s),
# multi-turn offset (i32), goal-position writes (u8, wraps), last fault report merged (u8),
# the servo's surroundings: the air around it (C) and its supply (V), f32 each, and whether its
# cable is pulled out of the daisy chain (u8, 0: plugged in; `ServoTwin.set_plugged`).
PRIVATE = struct.Struct("<ddiBBffB")
PRIVATE_SIZE = 32
TABLE_BLOCK = 4 + TABLE_SIZE + PRIVATE_SIZE
# Sensor block: raw position (servo frame, 2048 at angle 0, no offsets), present velocity,
# raw position trajectory, velocity trajectory, present current, present PWM, moving, moving
# status, fault report counter and its Hardware Error Status bits, and the winding's heating above
# the air around it (u16, 0.01 C).
SENSOR = struct.Struct("<iiiihhBBBBH")
SENSOR_BLOCK = 4 + SENSOR.size
SERVO_STRIDE = (TABLE_BLOCK + SENSOR_BLOCK + 63) // 64 * 64
_SEQ = struct.Struct("<I")


class SeqBlock:
    """Bytes behind a sequence counter: odd while being written; readers retry, never wait."""

    def __init__(self, buf: memoryview, offset: int, size: int) -> None:
        self._buf = buf
        self._seq = offset
        self.data = buf[offset + 4 : offset + 4 + size]
        self._last = bytes(self.data)

    def _bump(self) -> None:
        _SEQ.pack_into(self._buf, self._seq, (_SEQ.unpack_from(self._buf, self._seq)[0] + 1) & 0xFFFFFFFF)

    def begin(self) -> None:
        """Start an in-place update (the writer holds the bus lock, or is the block's only writer)."""
        self._bump()

    def end(self) -> None:
        self._bump()

    def write(self, data: bytes) -> None:
        """Replace the whole block at once."""
        self._bump()
        self.data[:] = data
        self._bump()

    def read(self) -> bytes:
        """A consistent copy; the previous one while a writer is midway (it never blocks)."""
        for _ in range(3):
            before = _SEQ.unpack_from(self._buf, self._seq)[0]
            if before & 1:
                continue
            data = bytes(self.data)
            if _SEQ.unpack_from(self._buf, self._seq)[0] == before:
                self._last = data
                return data
        return self._last


class BusLock:
    """A lock between threads (RLock) and between processes (a POSIX record lock on the mapping)."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._local = threading.RLock()
        self._depth = 0

    def acquire(self) -> bool:
        self._local.acquire()
        if self._depth == 0:
            fcntl.lockf(self._fd, fcntl.LOCK_EX, 1, 0)
        self._depth += 1
        return True

    def release(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            fcntl.lockf(self._fd, fcntl.LOCK_UN, 1, 0)
        self._local.release()

    def __enter__(self) -> BusLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class _Flag:
    """A u32 of the shared header, seen as a bool attribute (the server's stop and ready flags)."""

    def __init__(self, offset: int) -> None:
        self.offset = offset

    def __get__(self, bus: SharedBus, owner: type | None = None) -> bool:
        return bool(bus.flag(self.offset))

    def __set__(self, bus: SharedBus, value: bool) -> None:
        bus.set_flag(self.offset, int(value))


class SharedBus:
    """The mapping and its parts: `create` makes it in the owner, the constructor maps it in the server."""

    stop = _Flag(_STOP)  # set by the owner: the server returns
    ready = _Flag(_READY)  # set by the server once it serves

    def __init__(self, fd: int, n_servos: int) -> None:
        self.fd = fd
        self.n_servos = n_servos
        self._map = mmap.mmap(fd, HEADER_SIZE + n_servos * SERVO_STRIDE)
        self.buf = memoryview(self._map)
        self.lock = BusLock(fd)
        self.tables = [SeqBlock(self.buf, self._base(i), TABLE_SIZE + PRIVATE_SIZE) for i in range(n_servos)]
        self.sensors = [SeqBlock(self.buf, self._base(i) + TABLE_BLOCK, SENSOR.size) for i in range(n_servos)]
        # The fd carries the lock, and views of the mapping may outlive any close(): both go
        # when the last user of this object does.
        weakref.finalize(self, os.close, fd)

    @staticmethod
    def _base(i: int) -> int:
        return HEADER_SIZE + i * SERVO_STRIDE

    @classmethod
    def create(cls, n_servos: int) -> SharedBus:
        fd = os.memfd_create("dxl-twin", 0)  # anonymous: nothing to unlink, gone with its last user
        os.ftruncate(fd, HEADER_SIZE + n_servos * SERVO_STRIDE)
        return cls(fd, n_servos)

    def flag(self, offset: int) -> int:
        return struct.unpack_from("<I", self.buf, offset)[0]

    def set_flag(self, offset: int, value: int) -> None:
        struct.pack_into("<I", self.buf, offset, value)

    @property
    def priority(self) -> str:
        """The scheduling priority the server runs at: "none", "nice" (-10) or "fifo" (SCHED_FIFO 10)."""
        return PRIORITIES[self.flag(_PRIORITY)]

    @priority.setter
    def priority(self, value: str) -> None:
        self.set_flag(_PRIORITY, PRIORITIES.index(value))

    @property
    def link(self) -> str:
        """The USB adapter: "plugged", "unplugged", or what the owner asked ("unplug", "replug")."""
        return LINK_STATES[self.flag(_LINK)]

    @link.setter
    def link(self, value: str) -> None:
        self.set_flag(_LINK, LINK_STATES.index(value))

    @property
    def packets(self) -> int:
        return struct.unpack_from("<Q", self.buf, _PACKETS)[0]

    def count_packet(self) -> None:
        struct.pack_into("<Q", self.buf, _PACKETS, self.packets + 1)


class RemovedIds(MutableSet):
    """The set of servo IDs that no longer answer, kept as a bitmap in the shared header."""

    def __init__(self, shared: SharedBus) -> None:
        self._shared = shared

    def _bits(self) -> memoryview:
        return self._shared.buf[_REMOVED : _REMOVED + 32]

    def __contains__(self, dxl_id: object) -> bool:
        return isinstance(dxl_id, int) and 0 <= dxl_id < 256 and bool(self._bits()[dxl_id >> 3] & (1 << (dxl_id & 7)))

    def __iter__(self) -> Iterator[int]:
        return iter([i for i in range(256) if i in self])

    def __len__(self) -> int:
        return sum(bin(b).count("1") for b in self._bits())

    def add(self, dxl_id: int) -> None:
        with self._shared.lock:
            self._bits()[dxl_id >> 3] |= 1 << (dxl_id & 7)

    def discard(self, dxl_id: int) -> None:
        with self._shared.lock:
            self._bits()[dxl_id >> 3] &= ~(1 << (dxl_id & 7)) & 0xFF


class Faults:
    """Faults to inject into the bus, for tests; each counter is used up reply by reply.

    drop: replies to swallow; corrupt: replies whose CRC is flipped; truncate: replies cut short
    (the SDK's IndexError / RX_CORRUPT); delay, delayed: extra seconds before the next `delayed`
    replies; removed: IDs that no longer answer at all. The values live in shared memory, so a
    test sets them here and the server, wherever it runs, uses them up.
    """

    _COUNTERS = tuple(_FAULT_COUNTERS)

    def __init__(self, shared: SharedBus) -> None:
        object.__setattr__(self, "_shared", shared)
        object.__setattr__(self, "removed", RemovedIds(shared))

    def __getattr__(self, name: str) -> int | float:
        shared = object.__getattribute__(self, "_shared")
        if name in _FAULT_COUNTERS:
            return shared.flag(_FAULT_COUNTERS[name])
        if name == "delay":
            return struct.unpack_from("<d", shared.buf, _DELAY)[0]
        raise AttributeError(name)

    def __setattr__(self, name: str, value: float) -> None:
        shared = self._shared
        with shared.lock:
            if name in _FAULT_COUNTERS:
                shared.set_flag(_FAULT_COUNTERS[name], max(0, int(value)))
            elif name == "delay":
                struct.pack_into("<d", shared.buf, _DELAY, float(value))
            elif name == "removed":
                self.removed.clear()
                for dxl_id in value:
                    self.removed.add(dxl_id)
            else:
                raise AttributeError(name)

    def take(self, name: str) -> bool:
        """Use up one of a counter (the caller holds the lock); False when it is at 0."""
        left = self._shared.flag(_FAULT_COUNTERS[name])
        if left:
            self._shared.set_flag(_FAULT_COUNTERS[name], left - 1)
        return bool(left)

    def mangle(self, reply: bytes) -> tuple[bytes | None, float]:
        """The reply as the faults leave it (None when dropped), and the delay to wait before it."""
        delay = self.delay if self.take("delayed") else 0.0
        if self.take("drop"):
            return None, delay
        if self.take("corrupt"):
            return reply[:-1] + bytes([reply[-1] ^ 0xFF]), delay
        if self.take("truncate"):
            return reply[: len(reply) // 2], delay
        return reply, delay
