"""A Dynamixel XM430-W210 bus on a pseudo-terminal: Protocol 2.0 servos driving the twin world.

dynamixel-sdk opens the pty's path as it would open /dev/ttyUSB0. Each servo serves the XM430
control table (`sim.dxl_table`) with its access rules, and turns its goal current (mode 0) or
goal position (mode 3, through the position PID) into the torque of one joint of the world.
Present values come from the motor side of that joint, at the servo's resolution.

Run on its own for your own Dynamixel scripts: `python -m sim.dxl_twin [--ids 1 2]` prints the
pty path on its first line and serves, with the world in real time, until interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import pty
import select
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from sim import dxl_protocol as p
from sim.dxl_table import BY_NAME, FIELDS, OPERATING_MODES, TABLE_SIZE, Field
from sim.params import ServoParams, WorldParams
from sim.world import MOTORS, World

TORQUE_CONSTANT = 3.0 / 2.3  # N m/A, the XM430-W210's stall ratio at 12 V
CURRENT_UNIT = 2.69e-3  # A per Goal/Present Current unit
VELOCITY_UNIT = 0.229 * 2.0 * math.pi / 60.0  # rad/s per Present Velocity unit
PULSES_PER_REV = 4096
log = logging.getLogger(__name__)
CENTRE = 2048  # Present Position of a joint angle of 0
PWM_FULL = 885
WATCHDOG_UNIT = 0.020  # s per Bus Watchdog unit
WATCHDOG_EXPIRED = 0xFF  # the register reads -1 after expiry
GOAL_FIELDS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")


class ServoTwin:
    """One XM430-W210: its control table, access rules, watchdog, faults and motor model."""

    def __init__(self, dxl_id: int, stall_torque: float = 3.0, no_load_speed: float = 8.06) -> None:
        self.stall_torque = stall_torque
        self.no_load_speed = no_load_speed
        self.table = bytearray(TABLE_SIZE)
        self._boot = time.monotonic()
        self.reset_ram(eeprom=True)
        self.set("id", dxl_id)

    # -- table access ----------------------------------------------------------------------
    @property
    def dxl_id(self) -> int:
        return self.get("id")

    def get(self, name: str) -> int:
        f = BY_NAME[name]
        return int.from_bytes(self.table[f.addr : f.addr + f.size], "little", signed=f.signed)

    def set(self, name: str, value: int) -> None:
        f = BY_NAME[name]
        lo, hi = (-(1 << (8 * f.size - 1)), (1 << (8 * f.size - 1)) - 1) if f.signed else (0, (1 << 8 * f.size) - 1)
        self.table[f.addr : f.addr + f.size] = int(min(max(value, lo), hi)).to_bytes(f.size, "little", signed=f.signed)

    def reset_ram(self, eeprom: bool = False) -> None:
        """Power-on values of the RAM area (and of the EEPROM area too, for a factory reset)."""
        for f in FIELDS:
            if eeprom or not f.eeprom:
                self.set(f.name, f.default)
        self._integral = 0.0
        self.last_packet = time.monotonic()

    @property
    def alert(self) -> int:
        """The status packet's alert bit: set while a hardware error is latched."""
        return p.ALERT if self.get("hardware_error_status") else 0

    def read(self, addr: int, length: int) -> tuple[int, bytes]:
        """Error number and data of a READ."""
        if length < 1 or addr + length > TABLE_SIZE:
            return p.ERR_ACCESS, b""
        self.set("realtime_tick", int((time.monotonic() - self._boot) * 1000.0) % 32768)
        return 0, bytes(self.table[addr : addr + length])

    def write(self, addr: int, data: bytes) -> int:
        """Apply a WRITE if the table allows it; returns the error number (0 when applied)."""
        fields = [f for f in FIELDS if addr <= f.addr < addr + len(data)]
        covered = sum(f.size for f in fields)
        if not fields or fields[0].addr != addr or covered != len(data):
            return p.ERR_DATA_LENGTH
        for f in fields:
            value = int.from_bytes(data[f.addr - addr : f.addr - addr + f.size], "little", signed=f.signed)
            error = self._check(f, value)
            if error:
                return error
        for f in fields:
            value = int.from_bytes(data[f.addr - addr : f.addr - addr + f.size], "little", signed=f.signed)
            self._apply(f, value)
        return 0

    def _check(self, f: Field, value: int) -> int:
        if not f.writable or (f.eeprom and self.get("torque_enable")):
            return p.ERR_ACCESS
        if f.name in GOAL_FIELDS and self.get("bus_watchdog") == WATCHDOG_EXPIRED:
            return p.ERR_DATA_RANGE
        limits = {
            "operating_mode": value in OPERATING_MODES,
            "torque_enable": value in (0, 1),
            "return_delay_time": 0 <= value <= 254,
            "bus_watchdog": 0 <= value <= 127,
            "status_return_level": 0 <= value <= 2,
            "id": 0 <= value <= 252,
            "goal_current": abs(value) <= self.get("current_limit"),
            "goal_position": self.get("operating_mode") != 3
            or self.get("min_position_limit") <= value <= self.get("max_position_limit"),
        }
        if not limits.get(f.name, True):
            return p.ERR_DATA_LIMIT if f.name.startswith("goal") else p.ERR_DATA_RANGE
        if f.name == "torque_enable" and value and self.get("hardware_error_status"):
            return p.ERR_RESULT_FAIL
        return 0

    def _apply(self, f: Field, value: int) -> None:
        if f.name == "operating_mode" and value != self.get("operating_mode"):
            self.set("goal_current", self.get("current_limit"))  # as the firmware does
        if f.name == "torque_enable" and value and not self.get("torque_enable"):
            self.set("goal_position", self.get("present_position"))  # hold where it is
            self._integral = 0.0
        self.set(f.name, value)

    # -- time and faults -------------------------------------------------------------------
    def heard(self, now: float) -> None:
        """An instruction packet for this servo arrived: feed the watchdog."""
        self.last_packet = now

    def check_watchdog(self, now: float) -> None:
        """Stop the servo when its master has been silent for longer than the Bus Watchdog."""
        wd = self.get("bus_watchdog")
        if 0 < wd < WATCHDOG_EXPIRED and now - self.last_packet > wd * WATCHDOG_UNIT:
            self.set("bus_watchdog", WATCHDOG_EXPIRED)
            self.set("goal_current", 0)
            self.set("goal_velocity", 0)
            self.set("goal_position", self.get("present_position"))

    def raise_hardware_error(self, bits: int) -> None:
        """Latch Hardware Error Status bits: torque drops, only a reboot clears it."""
        self.set("hardware_error_status", self.get("hardware_error_status") | bits)
        self.set("torque_enable", 0)

    # -- the motor -------------------------------------------------------------------------
    def torque(self, velocity: float, dt: float) -> float:
        """The joint torque this servo applies now (N m), from its mode and goal values."""
        if not self.get("torque_enable"):
            return 0.0
        mode = self.get("operating_mode")
        if mode == 0:
            return self.get("goal_current") * CURRENT_UNIT * TORQUE_CONSTANT
        if mode == 3:
            return self._position_pid(velocity, dt)
        return 0.0  # the other modes are not modelled: the servo holds no torque

    def _position_pid(self, velocity: float, dt: float) -> float:
        """The XM430 position loop: PWM = KPP e + KPI sum(e) + KPD de/dt, as a voltage on the motor."""
        error = self.get("goal_position") - self.get("present_position")
        self._integral += error * dt * 1000.0  # the firmware integrates per millisecond
        kpp = self.get("position_p_gain") / 128.0
        kpi = self.get("position_i_gain") / 65536.0
        kpd = self.get("position_d_gain") / 16.0
        rate = -velocity / (2.0 * math.pi) * PULSES_PER_REV / 1000.0  # pulses per ms
        pwm = kpp * error + kpi * self._integral + kpd * rate
        limit = self.get("pwm_limit")
        duty = min(max(pwm, -limit), limit) / PWM_FULL
        # In voltage (PWM) control the back-EMF is not compensated: the torque-speed line applies.
        torque = self.stall_torque * (duty - velocity / self.no_load_speed)
        current_cap = self.get("current_limit") * CURRENT_UNIT * TORQUE_CONSTANT
        return min(max(torque, -current_cap), current_cap)

    def sense(self, angle: float, velocity: float, torque: float) -> None:
        """Present values from the motor side of the joint, at the servo's resolution."""
        position = CENTRE + self.get("homing_offset") + round(angle / (2.0 * math.pi) * PULSES_PER_REV)
        speed = round(velocity / VELOCITY_UNIT)
        self.set("present_position", position)
        self.set("present_velocity", speed)
        self.set("present_current", round(torque / TORQUE_CONSTANT / CURRENT_UNIT))
        self.set("moving", int(abs(speed) > self.get("moving_threshold")))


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


class BusPhysics:
    """Couples the bus to the world: servo torques in, motor-side joint state out."""

    CHUNK = 4  # physics substeps per servo-loop update: 150 Hz for the position PID

    def __init__(self, world: World, bus: DxlBusTwin) -> None:
        if len(bus.servos) < len(MOTORS):
            raise ValueError(f"the world has {len(MOTORS)} motors, the bus only {len(bus.servos)} servos")
        self.world = world
        self.bus = bus
        self.sense()

    def sense(self) -> None:
        """Copy the world's motor-side state into the first servos' present values."""
        js = self.world.joint_state()
        self.bus.sense(js.angle, js.velocity, js.torque)

    def advance(self, substeps: int) -> None:
        """Step the world `substeps` physics steps, refreshing servo torques every CHUNK."""
        dt = self.world.params.timestep
        done = 0
        while done < substeps:
            n = min(self.CHUNK, substeps - done)
            torque = self.bus.torques(self.world.joint_state().velocity, n * dt)
            self.world.step(torque, substeps=n)
            self.sense()
            done += n

    def run_realtime(self, stop: threading.Event) -> None:
        """Advance the world at wall-clock pace until `stop` is set; late chunks are skipped over."""
        period = self.CHUNK * self.world.params.timestep
        deadline = time.monotonic()
        while not stop.is_set():
            self.advance(self.CHUNK)
            deadline += period
            lag = time.monotonic() - deadline
            if lag > 10 * period:  # the machine stalled: do not try to catch up in a burst
                deadline = time.monotonic()
            elif lag < 0:
                time.sleep(-lag)


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr and exit 2 (no usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def main(argv: list[str] | None = None) -> int:
    """`python -m sim.dxl_twin`: serve the bus on a pty with the world in real time."""
    ap = _Parser(prog="python -m sim.dxl_twin", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--ids", type=int, nargs="+", default=[1, 2], help=f"servo IDs, {len(MOTORS)} or more (default 1 2)"
    )
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    args = ap.parse_args(argv)
    try:
        check_ids(args.ids)
    except ValueError as exc:
        ap.error(f"--ids: {exc}")
    if len(args.ids) < len(MOTORS):
        # The world's joints are each driven by one servo: a bus with fewer would leave one limp.
        ap.error(f"--ids: the world has {len(MOTORS)} motors ({', '.join(MOTORS)}), so give {len(MOTORS)} or more IDs")
    servo = ServoParams()
    # On its own the bus may use the servos' full torque (position moves); dtxd clamps to 0.3 N m.
    world = World(WorldParams(torque_limit=servo.stall_torque), seed=args.seed)
    stop = threading.Event()
    with DxlBusTwin(tuple(args.ids), stall_torque=servo.stall_torque) as bus:
        print(bus.port, flush=True)
        physics = BusPhysics(world, bus)
        with contextlib.suppress(KeyboardInterrupt):
            physics.run_realtime(stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
