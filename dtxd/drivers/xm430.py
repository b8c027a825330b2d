"""Dynamixel XM430-W210-R servos on one Protocol 2.0 bus, through dynamixel-sdk, in SI units.

The driver owns the bus from one thread (dynamixel-sdk busy-waits and its port lock is a plain
flag) and the port against other processes (an exclusive flock, as pyserial's `exclusive=True`
takes it). Each control cycle is one SYNC_READ of Torque Enable .. Present Position for all
servos and one GroupSyncWrite of Goal Current; once a second a SYNC_READ of input voltage and
temperature follows a write (`drivers.xm430_health`, the servos' health). Torque is only ever
turned off on servos that this driver turned on. The register map is `drivers.xm430_table`, the
retried transactions `drivers.xm430_bus`, the locked port and `scan` `drivers.xm430_port`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from dtxd.drivers.base import (
    CommError,
    DeviceNotFound,
    Driver,
    DriverError,
    HardwareFault,
    LifecycleError,
    PortError,
    State,
)
from dtxd.drivers.xm430_bus import XM430Bus
from dtxd.drivers.xm430_health import POLL_PERIOD, Health, Limits
from dtxd.drivers.xm430_table import (
    ADDR_BUS_WATCHDOG,
    ADDR_CURRENT_LIMIT,
    ADDR_GOAL_CURRENT,
    ADDR_OPERATING_MODE,
    ADDR_RETURN_DELAY,
    ADDR_TEMPERATURE_LIMIT,
    ADDR_TORQUE_ENABLE,
    MODE_CURRENT,
    MODEL_XM430_W210,
    OFFSET_CURRENT,
    OFFSET_HARDWARE_ERROR,
    OFFSET_POSITION,
    OFFSET_TICK,
    OFFSET_TORQUE,
    OFFSET_VELOCITY,
    OFFSET_WATCHDOG,
    WATCHDOG_EXPIRED,
)

log = logging.getLogger(__name__)
R = TypeVar("R")

# N m: the most any configuration may command. A third of the XM430-W210's 3.0 N m stall torque
# (12 V): this arm's 4 mm links and the drum need 0.3 N m (the paper's u_max), and a servo held
# near stall overheats and trips its overload shutdown.
TORQUE_CEILING = 1.0
# The XM430-W210's conversion from Goal/Present Current to torque (e-manual): 2.69 mA per unit,
# and its stall ratio, 3.0 N m at 2.3 A (12 V). The config may move them only within a narrow
# band (a servo's own calibration, within the spread of the model), so that no config can turn
# a command within `torque_limit` into more torque (issue 33: torque_constant = 0.1 and
# current_unit = 1e-4 made 0.01 N m stall torque).
KT_W210 = 3.0 / 2.3  # N m/A
CURRENT_UNIT_W210 = 2.69e-3  # A per unit
TORQUE_CONSTANT_RANGE = (0.9 * KT_W210, 1.1 * KT_W210)  # N m/A: +-10 %
CURRENT_UNIT_RANGE = (0.99 * CURRENT_UNIT_W210, 1.01 * CURRENT_UNIT_W210)  # A: +-1 %, it is a register unit
# The ceiling in Goal Current units, at the model's constants: 285 (0.9998 N m).
CEILING_CURRENT = math.floor(TORQUE_CEILING / (KT_W210 * CURRENT_UNIT_W210))


@dataclass(frozen=True)
class XM430Config:
    """The servo bus: port, servos and the unit conversions."""

    port: str = "/dev/dynamixel"  # the U2D2, as dtxd's udev rule names it (or /dev/ttyUSB0; the twin's pty)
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
        for key, (lo, hi), unit, model in (
            ("torque_constant", TORQUE_CONSTANT_RANGE, "N m/A", KT_W210),
            ("current_unit", CURRENT_UNIT_RANGE, "A", CURRENT_UNIT_W210),
        ):
            value = getattr(self, key)
            if not lo <= value <= hi:  # also refuses nan
                raise ValueError(
                    f"xm430.{key} must be in [{lo:.5g}, {hi:.5g}] {unit} (the XM430-W210's {model:.5g}"
                    f" within {'10' if key == 'torque_constant' else '1'} %), got {value:g}"
                )
        if not 0 <= self.zero_position <= 4095:
            # A zero beyond one turn reads the arm tens of radians away (20480: -26.5 rad at the
            # hard stops), which every limit downstream then fights at full torque.
            raise ValueError(
                f"xm430.zero_position must be 0..4095 (a Present Position within one encoder turn),"
                f" got {self.zero_position}"
            )

    @property
    def current_limit(self) -> int:
        """The Current Limit (38) written at activation, in Goal Current units: `torque_limit` at most.

        Taken at the larger of the config's constants and the model's, so that the real torque
        stays within `torque_limit` whichever of the two is the servo's truth; rounded down
        (0.3 N m: 85 units, 0.298 N m; rounded to nearest, 86 would give 0.302 N m).
        """
        per_unit = max(self.torque_constant, KT_W210) * max(self.current_unit, CURRENT_UNIT_W210)
        return min(CEILING_CURRENT, math.floor(self.torque_limit / per_unit + 1e-9))


@dataclass(frozen=True)
class JointReading:
    """Motor-side state of every servo, in SI units, in the order of `XM430Config.ids`."""

    angle: np.ndarray  # rad
    velocity: np.ndarray  # rad/s
    torque: np.ndarray  # N m, from Present Current
    ticks: np.ndarray  # ms, each servo's Realtime Tick (wraps at 32768)


class XM430Driver(Driver):
    """The servo bus as a driver: lifecycle, one cycle of read and write, reboot."""

    def __init__(self, config: XM430Config) -> None:
        super().__init__(f"xm430 {config.port}")
        self.config = config
        self._bus = XM430Bus(config.port, config.baudrate, config.ids, config.retries)
        self._bus_thread: ThreadPoolExecutor | None = None
        self._armed: set[int] = set()  # servos this driver turned torque on for (and not off since)
        self._tick_base = 0.0  # s added to unwrap the 32.768 s Realtime Tick
        self._last_tick: int | None = None
        self.watchdog_expiries = 0  # reads that found the servos stopped by their watchdog
        self._watchdog_armed = False  # set by the first command after activation
        self.torque_losses = 0  # reads that found an armed servo with Torque Enable 0
        self.fault_stops = 0  # torque-offs tried at once after a port fault (they fail when it is unplugged)
        self.health = Health(config.ids, self.name)  # temperature, input voltage, hardware errors
        self.poll_period = POLL_PERIOD  # s between health polls (inf: none after the one at configure)
        self._polled_at = math.inf  # host monotonic s of the last health poll tried (inf: none yet)
        self._poll_queued = False

    @property
    def retried(self) -> int:
        """Transactions that needed a retry."""
        return self._bus.retried

    @property
    def comm_errors(self) -> int:
        """Transactions that failed after all retries."""
        return self._bus.comm_errors

    @property
    def port_errors(self) -> int:
        """Transactions that the port itself failed (an unplug, a second reader): PortError."""
        return self._bus.port_errors

    # -- threading -------------------------------------------------------------------------
    def _on_bus(self, fn: Callable[[], R]) -> R:
        """Run `fn` on the bus thread and wait for it."""
        if self._bus_thread is None:
            raise LifecycleError(f"{self.name}: not configured")
        return self._bus_thread.submit(fn).result()

    # -- lifecycle hooks -------------------------------------------------------------------
    def _on_configure(self) -> None:
        self._bus_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xm430-bus")
        self._on_bus(self._open_and_ping)

    def _open_and_ping(self) -> None:
        cfg = self.config
        self._bus.open()
        missing, wrong = [], []
        for dxl_id in cfg.ids:
            model = self._bus.ping(dxl_id)
            if model is None:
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
            self.health.set_limits(dxl_id, Limits.parse(self._bus.read_block(dxl_id, ADDR_TEMPERATURE_LIMIT, 5)))
        self._poll_health()  # before the check: a servo that stopped itself shows why (85 C) in the status
        try:
            for dxl_id in cfg.ids:
                self._bus.check_hardware(dxl_id)
        finally:
            self.health.hardware(self._bus.hardware_status)

    def _on_activate(self) -> None:
        self._on_bus(self._activate)

    def _activate(self) -> None:
        cfg, bus = self.config, self._bus
        for dxl_id in cfg.ids:
            bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
            self._set_current_limit(dxl_id)  # EEPROM: only with torque off
            bus.write(dxl_id, ADDR_OPERATING_MODE, 1, MODE_CURRENT)
            bus.write(dxl_id, ADDR_RETURN_DELAY, 1, cfg.return_delay_time)
            bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)  # clears an earlier expiry
            bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)  # a mode change sets it to Current Limit
        # The watchdog is armed with the first command (`_send`), not here: until then the goal
        # is zero current, and the time a master takes to start its loop is no silence to stop.
        self._watchdog_armed = False
        for dxl_id in cfg.ids:
            # Armed before the write: a write whose reply was lost may still have turned it on.
            self._armed.add(dxl_id)
            bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 1)

    def _set_current_limit(self, dxl_id: int) -> None:
        """Current Limit (38) from `torque_limit`, so that the servo itself refuses more; checked by reading it back.

        Written only when it differs: it is in EEPROM, which wears with every write.
        """
        bus, limit = self._bus, self.config.current_limit
        if bus.read(dxl_id, ADDR_CURRENT_LIMIT, 2) != limit:
            bus.write(dxl_id, ADDR_CURRENT_LIMIT, 2, limit)
            log.info(
                "%s: servo %d Current Limit set to %d (%g N m)", self.name, dxl_id, limit, self.config.torque_limit
            )
        got = bus.read(dxl_id, ADDR_CURRENT_LIMIT, 2)
        if got != limit:
            raise HardwareFault(
                f"servo {dxl_id} on {self.config.port}: Current Limit reads {got} after writing {limit}"
                " (xm430.torque_limit); the servo would not enforce the torque limit"
            )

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
                self._bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
            except DriverError as exc:
                failures.append(str(exc))
                continue
            self._armed.discard(dxl_id)
            # After a watchdog expiry the servo refuses goal writes (data range), and with
            # torque off the goal no longer matters: zero it where the servo lets us.
            with contextlib.suppress(DriverError):
                self._bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
        if failures:
            raise CommError("; ".join(failures))
        if armed:
            log.info("%s: torque off on servos %s", self.name, armed)

    def _on_close(self) -> None:
        if self._bus_thread is None:
            return
        try:
            if self._bus.is_open and self._armed:
                self._on_bus(self._torque_off)
        finally:
            self._on_bus(self._bus.close)
            self._bus_thread.shutdown(wait=True)
            self._bus_thread = None

    # -- the cycle -------------------------------------------------------------------------
    def read(self) -> JointReading:
        """One sync read of all servos; emits and returns the reading (blocks the caller)."""
        return self._on_bus(self._read_and_emit)

    def write(self, torque: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """Clamp, convert and sync-write the torques (N m); returns the goal currents sent.

        Once every `poll_period` it then queues the health poll on the bus thread, without
        waiting for it: it runs while the caller computes its next command.
        """
        goal = self._on_bus(lambda: self._send(torque))
        self._queue_poll()
        return goal

    # -- the servos' health ------------------------------------------------------------------
    def poll_health(self) -> Health:
        """Read every servo's input voltage and temperature now (blocks the caller); the health."""
        self._on_bus(self._poll_health)
        return self.health

    def _poll_health(self) -> None:
        self._polled_at = time.monotonic()
        raw = self._bus.sync_read_health()
        readings = {
            i: (int.from_bytes(r[0:2], "little") / 10.0, r[2]) for i, r in zip(self.config.ids, raw, strict=True)
        }
        self.health.update(readings)
        self.health.hardware(self._bus.hardware_status)  # an alert bit in a reply: its register was read

    def _queue_poll(self) -> None:
        """The health poll on the bus thread, behind the write, when it is due."""
        pool = self._bus_thread
        if self._poll_queued or pool is None or time.monotonic() < self._polled_at + self.poll_period:
            return  # a failed poll waits its period too: it is not queued again every tick
        self._poll_queued = True
        try:
            pool.submit(self._poll_in_background)
        except RuntimeError:  # the pool shut down meanwhile (close)
            self._poll_queued = False

    def _poll_in_background(self) -> None:
        """The poll, whose failure never fails the driver: the cycle's own reads find a bus fault."""
        try:
            if self.state is State.ACTIVE and self._bus.is_open:
                self._poll_health()
        except Exception as exc:  # a lost reply, a port gone: counted, and left to the cycle
            self.health.failed(f"{type(exc).__name__}: {exc}")
        finally:
            self._poll_queued = False

    def _require_active(self) -> None:
        if self.state is not State.ACTIVE:
            raise LifecycleError(f"{self.name}: cycle needs an active driver, it is {self.state.value}")

    def _read_and_emit(self) -> JointReading:
        self._require_active()
        raw = self._cycle_step(self._read_state)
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

    def _read_state(self) -> list[bytes]:
        """The cycle's sync read; each servo's Hardware Error Status in it goes to the health."""
        status = self._bus.hardware_status
        try:
            raw = self._bus.sync_read_state()
        except HardwareFault:  # an alert bit: the bus read the register to name the error
            self.health.hardware(status)
            raise
        for dxl_id, r in zip(self.config.ids, raw, strict=True):
            status[dxl_id] = r[OFFSET_HARDWARE_ERROR]
        self.health.hardware(status)
        return raw

    def _device_time(self, tick: int) -> float:
        """The first servo's Realtime Tick, unwrapped, in seconds."""
        if self._last_tick is not None and tick < self._last_tick:
            self._tick_base += 32.768
        self._last_tick = tick
        return self._tick_base + tick / 1000.0

    def _send(self, torque: np.ndarray | tuple[float, ...]) -> np.ndarray:
        self._require_active()
        cfg = self.config
        u = np.asarray(torque, dtype=float)
        if u.shape != (len(cfg.ids),) or not np.all(np.isfinite(u)):
            raise ValueError(f"torque must be {len(cfg.ids)} finite numbers, got {torque!r}")
        u = np.clip(u, -cfg.torque_limit, cfg.torque_limit)
        # The ceiling in Goal Current units: the servo refuses a goal beyond its Current Limit,
        # and a refused SYNC_WRITE (no reply) would leave the last goal standing.
        limit = cfg.current_limit
        goal = np.clip(np.round(u / cfg.torque_constant / cfg.current_unit), -limit, limit).astype(int)
        if not self._watchdog_armed:
            self._cycle_step(self._arm_watchdog)
        self._cycle_step(lambda: self._bus.sync_write_goal_current(goal.tolist()))
        return goal

    def _arm_watchdog(self) -> None:
        """Set every servo's Bus Watchdog: from now on a master silent for `watchdog` x 20 ms stops the arm."""
        for dxl_id in self.config.ids:
            self._bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, self.config.watchdog)
        self._watchdog_armed = True

    def _cycle_step(self, fn: Callable[[], R]) -> R:
        """A cycle transaction; its failure (after the retries) puts the driver in ERROR."""
        try:
            return fn()
        except DriverError as exc:
            self.fail(str(exc))
            if isinstance(exc, PortError):
                self._fault_stop()
            raise

    def _fault_stop(self) -> None:
        """After a port fault, torque off at once where the servos still hear us.

        The port may only have lost a reply to a second reader: the servos then still take the
        torque-off, even when its reply is stolen too. Unplugged, it fails, and the Bus Watchdog
        stops the arm instead. Either way the supervisor reopens the port later.
        """
        self.fault_stops += 1
        try:
            self._torque_off()
        except DriverError as exc:
            log.warning(
                "%s: torque off after the port fault failed (the Bus Watchdog stops the arm): %s", self.name, exc
            )

    # -- maintenance -----------------------------------------------------------------------
    def rearm(self) -> None:
        """After a watchdog expiry: clear and re-arm every servo's watchdog (ERROR -> ACTIVE)."""
        if self.state not in (State.ACTIVE, State.ERROR):
            raise LifecycleError(f"{self.name}: rearm needs an active driver or one in error")

        def rearm_all() -> None:
            for dxl_id in self.config.ids:
                self._bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
                self._bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
            self._arm_watchdog()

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
        self._on_bus(lambda: self._bus.reboot(dxl_id))
        self._armed.discard(dxl_id)  # it comes back with torque off
        self._state = State.INACTIVE
        self._error = None


def _servos(ids: list[int]) -> str:
    return f"servo {ids[0]}" if len(ids) == 1 else f"servos {', '.join(map(str, ids))}"


def _field(replies: list[bytes], offset: int, size: int, signed: bool = True) -> np.ndarray:
    """One little-endian field out of every servo's reply."""
    return np.array([int.from_bytes(r[offset : offset + size], "little", signed=signed) for r in replies])


class WatchdogExpired(DriverError):
    """The servos stopped themselves: no packet reached them within the Bus Watchdog time."""


class TorqueDisabled(HardwareFault):
    """A servo that this driver armed reads Torque Enable 0: it no longer drives its joint."""
