"""Servo bring-up: give factory-new (or mis-set) XM430-W210s the settings dtxd drives them with, and zero the joints.

`setup` finds the servos on a port at every baud rate (`drivers.xm430_port.scan`), decides which
servo gets which of the configured IDs (refusing what it cannot decide), and for each one:
clears a latched hardware error by REBOOT, turns torque off (a servo refuses EEPROM writes with
torque on), writes Operating Mode (current), Return Delay Time, Drive Mode (normal), then the ID
and the Baud Rate, and checks that it answers as its new self. It changes only what differs, so a
second run changes nothing.

`zero` records the pose the user holds the arm in as every joint's 0 rad. `XM430Config` has one
`zero_position` for all servos, so each servo's own offset goes into its Homing Offset (EEPROM,
kept across power cycles): at the held pose every servo then reads `ZERO_READING`, the middle of
one encoder turn, which is the `zero_position` to configure. A joint within half a turn of its
zero reads the same after a power cycle, when the servo knows one turn only.

The port is held locked for the whole bring-up (`drivers.xm430_port.open_port`), so a running
daemon and a bring-up never share a bus. Addresses are `drivers.xm430_table`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

from dynamixel_sdk import COMM_SUCCESS

from dtxd.drivers.base import CommError, DeviceNotFound, DriverError, HardwareFault
from dtxd.drivers.xm430_bus import XM430Bus
from dtxd.drivers.xm430_port import SCAN_BAUDRATES, PortInUse, scan
from dtxd.drivers.xm430_table import (
    ADDR_BAUD_RATE,
    ADDR_DRIVE_MODE,
    ADDR_HARDWARE_ERROR,
    ADDR_HOMING_OFFSET,
    ADDR_ID,
    ADDR_OPERATING_MODE,
    ADDR_PRESENT_POSITION,
    ADDR_RETURN_DELAY,
    ADDR_TORQUE_ENABLE,
    BAUD_RATE_VALUES,
    DRIVE_MODE_NORMAL,
    MODE_CURRENT,
    MODEL_XM430_W210,
    OPERATING_MODES,
    PACKET_ERRORS,
    PULSES_PER_REV,
    hardware_error_meaning,
)

log = logging.getLogger(__name__)

REBOOT_TIMEOUT = 3.0  # s for a servo to answer again after a REBOOT (or at its new baud rate)
ZERO_READING = 2048  # Present Position of every joint at its zero pose once `zero` has run
# The rates dynamixel-sdk's PortHandler can set (4.5 Mbit/s, Baud Rate 7, it cannot).
SDK_BAUDRATES = tuple(b for b in BAUD_RATE_VALUES if b != 4_500_000)


class SetupRefused(DriverError):
    """The servos found do not say which is which, or are not XM430-W210s: nothing was written."""


@dataclass(frozen=True)
class Found:
    """One servo a broadcast ping found."""

    dxl_id: int
    baudrate: int
    model: int


@dataclass(frozen=True)
class SetupResult:
    """What `setup` did to one servo: where it was, where it is now, the changes in words."""

    found: Found
    dxl_id: int
    baudrate: int
    changes: tuple[str, ...]
    settings: str  # the settings it has now, in words

    def line(self) -> str:
        f = self.found
        if not self.changes:
            return f"servo {self.dxl_id} at {self.baudrate} bit/s: nothing to change ({self.settings})"
        where = f"servo {f.dxl_id} at {f.baudrate} bit/s"
        if (f.dxl_id, f.baudrate) != (self.dxl_id, self.baudrate):
            where += f" -> ID {self.dxl_id} at {self.baudrate} bit/s"
        return f"{where}: {', '.join(self.changes)}"


@dataclass(frozen=True)
class ZeroResult:
    """One joint zeroed: what it read at the held pose, its Homing Offset before and after, what it reads now."""

    dxl_id: int
    present: int
    old_offset: int
    offset: int
    reads: int

    def line(self) -> str:
        change = f"{self.old_offset} -> {self.offset}" if self.offset != self.old_offset else f"{self.offset} (kept)"
        return (
            f"servo {self.dxl_id}: Present Position {self.present} at the zero pose; Homing Offset {change};"
            f" it reads {self.reads} there now"
        )


class SetupBus(XM430Bus):
    """The bus of `XM430Bus` (its retries and errors) that can also change the port's baud rate, for bring-up."""

    def __init__(self, port: str, baudrate: int, retries: int = 2) -> None:
        super().__init__(port, baudrate, (), retries)

    def set_baudrate(self, baudrate: int) -> None:
        """Talk at another rate on the open port (the lock is kept)."""
        if baudrate == self.baudrate:
            return

        def once() -> None:
            if not self._port.setBaudRate(baudrate):
                raise DeviceNotFound(f"servo port {self.port_name}: dynamixel-sdk cannot set {baudrate} bit/s")

        self._guarded(f"switching to {baudrate} bit/s", once)
        self.baudrate = baudrate

    def read(self, dxl_id: int, addr: int, size: int, signed: bool = False) -> int:
        """One control-table item (1, 2 or 4 bytes), retried; the status's alert bit is not an error here."""
        value = super().read(dxl_id, addr, size)
        return value - (1 << (8 * size)) if signed and value >= 1 << (8 * size - 1) else value

    def write_and_move(self, dxl_id: int, addr: int, value: int) -> None:
        """Write the ID or the Baud Rate: once, not retried, since a servo that took it answers elsewhere.

        Its status may come under the old ID or the new one, or be lost: the caller finds the
        servo where it should now be. An error in the status (torque on: access error) raises.
        """
        what = f"write of address {addr} to servo {dxl_id}"
        result, error = self._guarded(what, lambda: self._ph.write1ByteTxRx(self._port, dxl_id, addr, value))
        if result == COMM_SUCCESS and error & 0x7F:
            meaning = PACKET_ERRORS.get(error & 0x7F, f"error {error & 0x7F}")
            raise DriverError(f"servo {dxl_id} on {self.port_name} writing address {addr}: {meaning}")

    def reboot_and_wait(self, dxl_id: int) -> None:
        """REBOOT, sent once (a servo already rebooting cannot answer a retry), then wait until it answers."""
        # Its status may be lost, or come with the alert bit of the error it clears: neither is a failure.
        self._guarded(f"reboot of servo {dxl_id}", lambda: self._ph.reboot(self._port, dxl_id))
        if self.wait_answer(dxl_id) is None:
            raise CommError(
                f"servo {dxl_id} on {self.port_name} did not answer within {REBOOT_TIMEOUT:g} s of its reboot"
            )

    def wait_answer(self, dxl_id: int, seconds: float = REBOOT_TIMEOUT) -> int | None:
        """The servo's model number once it answers a ping, None if it does not within `seconds`."""
        deadline = time.monotonic() + seconds
        while True:
            model = self.ping(dxl_id)
            if model is not None or time.monotonic() > deadline:
                return model


# -- setup ----------------------------------------------------------------------------------
def find(port: str, baudrates: Sequence[int] = SCAN_BAUDRATES) -> list[Found]:
    """Every servo on `port` at any of `baudrates`, by broadcast ping (as `dtxd scan`), sorted by ID."""
    try:
        results = scan([port], tuple(baudrates))
    except PortInUse:
        raise
    except DeviceNotFound as exc:
        raise DeviceNotFound(f"{exc} (`dtxd scan` lists the serial ports and the servos on them)") from None
    return sorted(
        (Found(i, r.baudrate, model) for r in results for i, model in r.servos.items()),
        key=lambda f: (f.dxl_id, f.baudrate),
    )


def assign(port: str, found: list[Found], ids: Sequence[int], baudrates: Sequence[int]) -> list[tuple[Found, int]]:
    """Which found servo gets which of `ids`: SetupRefused when that is not clear, DeviceNotFound for none.

    The servos get `ids` in the order of their found IDs. Servos found at exactly `ids` keep
    them (a set-up bus is left as it is, whatever order `ids` has); a servo that already has one
    of `ids` but would get another is refused, since which joint is which is then a guess.
    """
    rates = ", ".join(map(str, baudrates))
    if not found:
        raise DeviceNotFound(
            f"no servo answered on {port} at {rates} bit/s: check the servos' power and cable,"
            " or try `dtxd scan` for the other ports"
        )
    by_id: dict[int, list[Found]] = {}
    for f in found:
        by_id.setdefault(f.dxl_id, []).append(f)
    shared = {i: fs for i, fs in by_id.items() if len(fs) > 1}
    if shared:
        i, fs = next(iter(shared.items()))
        at = " and ".join(str(f.baudrate) for f in fs)
        raise SetupRefused(
            f"servos on {port} share ID {i} (it answers at {at} bit/s): connect one servo at a time and run"
            " `dtxd servo setup --ids N` for each"
        )
    wrong = [f for f in found if f.model != MODEL_XM430_W210]
    if wrong:
        what = ", ".join(f"ID {f.dxl_id} (model {f.model})" for f in wrong)
        raise SetupRefused(
            f"servos on {port} that are not XM430-W210 (model {MODEL_XM430_W210}): {what}; nothing written"
        )
    listed = ", ".join(f"ID {f.dxl_id} at {f.baudrate} bit/s" for f in found)
    if len(found) != len(ids):
        raise SetupRefused(
            f"found {len(found)} servo{'s' * (len(found) != 1)} on {port} ({listed}) for {len(ids)} ID"
            f"{'s' * (len(ids) != 1)} ({', '.join(map(str, ids))}): connect exactly those servos, or give --ids"
        )
    if {f.dxl_id for f in found} == set(ids):
        return [(f, f.dxl_id) for f in found]
    pairs = list(zip(found, ids, strict=True))
    clash = [(f, i) for f, i in pairs if f.dxl_id in ids and f.dxl_id != i]
    if clash:
        f, i = clash[0]
        raise SetupRefused(
            f"servo {f.dxl_id} on {port} already has one of the IDs {', '.join(map(str, ids))} but would become"
            f" {i} in the order of the found IDs ({listed}): which joint is which is not clear; connect one"
            " servo at a time and run `dtxd servo setup --ids N` for each"
        )
    return pairs


def check_baudrate(baudrate: int) -> int:
    """`baudrate` if the servos and dynamixel-sdk can both talk at it, else ValueError."""
    if baudrate not in SDK_BAUDRATES:
        raise ValueError(
            f"baud rate {baudrate} bit/s: choose one of {', '.join(map(str, SDK_BAUDRATES))}"
            " (the XM430's rates that dynamixel-sdk can set)"
        )
    return baudrate


def setup(
    port: str,
    ids: Sequence[int],
    baudrate: int,
    return_delay: int = 0,
    baudrates: Sequence[int] = SCAN_BAUDRATES,
    retries: int = 2,
    found: list[Found] | None = None,
) -> list[SetupResult]:
    """Find the servos on `port` and give them `ids`, `baudrate`, current mode, `return_delay`, normal drive mode.

    `found` skips the search (the servos `find` returned). Raises DeviceNotFound (no servo, no
    port), SetupRefused (nothing written), HardwareFault (an error a reboot does not clear) and
    CommError; a servo set up before the failure keeps its new settings.
    """
    check_baudrate(baudrate)
    found = find(port, baudrates) if found is None else found
    plan = assign(port, found, ids, baudrates)
    bus = SetupBus(port, plan[0][0].baudrate, retries)
    bus.open()
    try:
        results = [_bring_up(bus, f, dxl_id, baudrate, return_delay) for f, dxl_id in plan]
        bus.set_baudrate(baudrate)
        for r in results:
            _verify(bus, r.dxl_id, baudrate, return_delay)
        return results
    finally:
        bus.close()


def _words(addr: int, value: int) -> str:
    if addr == ADDR_OPERATING_MODE:
        return f"{OPERATING_MODES.get(value, f'mode {value}')}"
    if addr == ADDR_RETURN_DELAY:
        return f"{2 * value} us"
    return "normal" if value == DRIVE_MODE_NORMAL else f"0x{value:02x}"


def _bring_up(bus: SetupBus, f: Found, dxl_id: int, baudrate: int, return_delay: int) -> SetupResult:
    """One servo, at its found ID and rate: clear its error, write what differs, then move it."""
    port = bus.port_name
    bus.set_baudrate(f.baudrate)
    changes = []
    status = bus.read(f.dxl_id, ADDR_HARDWARE_ERROR, 1)
    if status:
        meaning = hardware_error_meaning(status)
        log.info("servo %d on %s: hardware error 0x%02x (%s): rebooting it", f.dxl_id, port, status, meaning)
        bus.reboot_and_wait(f.dxl_id)
        left = bus.read(f.dxl_id, ADDR_HARDWARE_ERROR, 1)
        if left:
            raise HardwareFault(
                f"servo {f.dxl_id} on {port}: hardware error 0x{left:02x} ({hardware_error_meaning(left)}) is still"
                " there after a reboot: let it cool down, check its supply voltage and load, then run this again"
            )
        changes.append(f"{meaning} (0x{status:02x}) cleared by reboot")
    if bus.read(f.dxl_id, ADDR_TORQUE_ENABLE, 1):
        bus.write(f.dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
        changes.append("torque off")
    names = {ADDR_OPERATING_MODE: "operating mode", ADDR_RETURN_DELAY: "return delay", ADDR_DRIVE_MODE: "drive mode"}
    wanted = {ADDR_OPERATING_MODE: MODE_CURRENT, ADDR_RETURN_DELAY: return_delay, ADDR_DRIVE_MODE: DRIVE_MODE_NORMAL}
    for addr, want in wanted.items():
        have = bus.read(f.dxl_id, addr, 1)
        if have != want:
            bus.write(f.dxl_id, addr, 1, want)
            changes.append(f"{names[addr]} {_words(addr, have)} -> {_words(addr, want)}")
    if dxl_id != f.dxl_id:
        bus.write_and_move(f.dxl_id, ADDR_ID, dxl_id)
        if bus.wait_answer(dxl_id, 1.0) is None:
            raise CommError(f"servo {f.dxl_id} on {port} does not answer as ID {dxl_id} after its ID was written")
        changes.append(f"ID {f.dxl_id} -> {dxl_id}")
    if baudrate != f.baudrate:
        bus.write_and_move(dxl_id, ADDR_BAUD_RATE, BAUD_RATE_VALUES[baudrate])
        bus.set_baudrate(baudrate)
        if bus.wait_answer(dxl_id, 1.0) is None:
            raise CommError(
                f"servo {dxl_id} on {port} does not answer at {baudrate} bit/s after its baud rate was written"
            )
        changes.append(f"baud rate {f.baudrate} -> {baudrate} bit/s")
    settings = ", ".join(f"{names[a]} {_words(a, v)}" for a, v in wanted.items()) + ", no hardware error"
    return SetupResult(f, dxl_id, baudrate, tuple(changes), settings)


def _verify(bus: SetupBus, dxl_id: int, baudrate: int, return_delay: int) -> None:
    """The servo answers at its ID and rate with the settings setup gave it (CommError otherwise)."""
    port = bus.port_name
    model = bus.wait_answer(dxl_id, 1.0)
    if model != MODEL_XM430_W210:
        raise CommError(f"servo {dxl_id} does not answer on {port} at {baudrate} bit/s after setup")
    want = {
        ADDR_ID: dxl_id,
        ADDR_BAUD_RATE: BAUD_RATE_VALUES[baudrate],
        ADDR_OPERATING_MODE: MODE_CURRENT,
        ADDR_RETURN_DELAY: return_delay,
        ADDR_DRIVE_MODE: DRIVE_MODE_NORMAL,
        ADDR_HARDWARE_ERROR: 0,
    }
    wrong = {a: (v, bus.read(dxl_id, a, 1)) for a, v in want.items()}
    wrong = {a: vs for a, vs in wrong.items() if vs[0] != vs[1]}
    if wrong:
        what = ", ".join(f"address {a} reads {have}, not {v}" for a, (v, have) in wrong.items())
        raise CommError(f"servo {dxl_id} on {port} did not keep its settings: {what}")


# -- zero -----------------------------------------------------------------------------------
def zero(port: str, baudrate: int, ids: Sequence[int], retries: int = 2) -> list[ZeroResult]:
    """Torque off, and make every servo read `ZERO_READING` at the pose it is held in (its Homing Offset).

    DeviceNotFound when a servo does not answer at `baudrate` (run `dtxd servo setup`),
    HardwareFault when one has a hardware error latched.
    """
    bus = SetupBus(port, baudrate, retries)
    bus.open()
    try:
        missing = [i for i in ids if bus.ping(i) is None]
        if missing:
            raise DeviceNotFound(
                f"servo{'s' * (len(missing) > 1)} {', '.join(map(str, missing))} not answering on {port} at"
                f" {baudrate} bit/s: run `dtxd servo setup` (or `dtxd scan` to see what is there)"
            )
        for dxl_id in ids:
            status = bus.read(dxl_id, ADDR_HARDWARE_ERROR, 1)
            if status:
                raise HardwareFault(
                    f"servo {dxl_id} on {port}: hardware error 0x{status:02x} ({hardware_error_meaning(status)}):"
                    " run `dtxd servo setup` to clear it, then zero again"
                )
        for dxl_id in ids:  # all limp first: the user holds the whole arm
            bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
        return [_zero_one(bus, dxl_id) for dxl_id in ids]
    finally:
        bus.close()


def _zero_one(bus: SetupBus, dxl_id: int) -> ZeroResult:
    present = bus.read(dxl_id, ADDR_PRESENT_POSITION, 4, signed=True)
    old = bus.read(dxl_id, ADDR_HOMING_OFFSET, 4, signed=True)
    # Present Position = actual position + Homing Offset. At power-on the actual position is
    # within one turn, so the offset is taken against that: the pose reads ZERO_READING after
    # every power cycle, not only now.
    offset = ZERO_READING - (present - old) % PULSES_PER_REV
    if offset != old:
        bus.write(dxl_id, ADDR_HOMING_OFFSET, 4, offset)
    reads = bus.read(dxl_id, ADDR_PRESENT_POSITION, 4, signed=True)
    if round((reads - ZERO_READING) / PULSES_PER_REV):
        # Whole turns counted since power-on (current mode counts them): a reboot starts again within one turn.
        bus.reboot_and_wait(dxl_id)
        reads = bus.read(dxl_id, ADDR_PRESENT_POSITION, 4, signed=True)
    return ZeroResult(dxl_id, present, old, offset, reads)
