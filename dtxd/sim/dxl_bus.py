"""The Dynamixel bus twin: XM430 servos answering Protocol 2.0 on a pseudo-terminal, with fault injection.

dynamixel-sdk opens the pty's path as it would open /dev/ttyUSB0. The server
(`sim.dxl_server`) answers it from a process of its own by default, so that a loaded daemon
(its Python threads, the GIL) cannot delay a reply; `serve="thread"` keeps it in this
process. The servos' control tables (`sim.dxl_servo`) live in shared memory
(`sim.dxl_shared`); the world side here (`torques`, `sense`, driven by `sim.rig.BusPhysics`)
runs each servo's controllers and motor (`sim.dxl_motor`) on copies of them. `faults` drops,
corrupts, truncates or delays replies for tests, and `hardware_errors` starts servos with a
hardware error latched (an overload from before: only a REBOOT clears it). Each servo's
surroundings (`ServoTwin.set_environment`: the air at 30 C, a 12 V supply) make its Present
Temperature and Present Input Voltage; past its limits it latches the overheating or voltage error. `port` is a stable
path (a symlink to the pty, as udev's /dev/serial/by-id links are): `unplug` pulls the USB
adapter (the pty closes under its users and the path goes away) and `replug` brings a new pty
back behind the same path. Servos may share an ID, as factory-new XM430s (all ID 1, 57600
bit/s) do: each acts on a packet for that ID and their replies collide (a corrupt packet), so
they are set up one at a time, with `unplug_servo` / `plug_servo` pulling one servo's cable out
of the daisy chain (it is then off) and putting it back (it powers up).

The EEPROM area of a control table (ID, Baud Rate, Operating Mode, Return Delay Time, Drive
Mode, Homing Offset) is kept across a REBOOT, which resets the RAM area only, and a servo answers
at a new ID or baud rate from the packet after the write on (`dtxd servo setup` relies on both).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dtxd.sim.dxl_motor import CENTRE, MotorModel
from dtxd.sim.dxl_server import BusServer, open_pty, point_link, raise_priority, set_line_speed
from dtxd.sim.dxl_servo import AIR, SUPPLY, ServoTwin
from dtxd.sim.dxl_shared import PRIORITIES, SENSOR, Faults, SharedBus
from dtxd.sim.dxl_table import BAUD_RATES

ROOT = Path(__file__).resolve().parents[1]
SERVE_MODES = ("process", "thread")
DEFAULT_BAUDRATE = 1_000_000  # the arm's servos were set to 1 Mbit/s (Baud Rate 3), as dtxd talks
START_TIMEOUT = 20.0  # s for the server's process to come up, on a loaded machine


class DxlBusTwin:
    """Servos on one pseudo-terminal, answered by a server process (or thread); the world's motors behind them."""

    def __init__(
        self,
        ids: tuple[int, ...] = (1, 2),
        stall_torque: float = 3.0,
        baudrate: int = DEFAULT_BAUDRATE,
        serve: str = "process",
        priority: str = "auto",
        hardware_errors: dict[int, int] | None = None,
    ) -> None:
        check_ids(ids, distinct=False)  # servos may share an ID, as factory-new ones do
        hardware_errors = dict(hardware_errors or {})
        bad = {i: b for i, b in hardware_errors.items() if i not in ids or not 1 <= b <= 0xFF}
        if bad:
            raise ValueError(f"hardware_errors must map servo IDs of {ids} to Hardware Error Status bits, got {bad}")
        baud_index = _baud_index(baudrate)
        if serve not in SERVE_MODES or priority not in (*PRIORITIES, "auto"):
            raise ValueError(f"serve must be one of {SERVE_MODES} and priority auto or one of {PRIORITIES}")
        self.serve, self._priority = serve, priority
        self._shared = SharedBus.create(len(ids))
        self.lock = self._shared.lock
        self.faults = Faults(self._shared)
        blocks = zip(self._shared.tables, self._shared.sensors, strict=True)
        self.servos = [ServoTwin(table, sensor, self.lock) for table, sensor in blocks]
        self.motors = [MotorModel(stall_torque) for _ in ids]
        for sensor, servo, dxl_id in zip(self._shared.sensors, self.servos, ids, strict=True):
            sensor.write(SENSOR.pack(CENTRE, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
            servo.reset_ram(eeprom=True)
            servo.set_environment(AIR, SUPPLY)  # a room at 30 C, a 12 V supply
            servo.set("id", dxl_id)
            servo.set("baud_rate", baud_index)
            if dxl_id in hardware_errors:  # powered up with the error latched: torque off until a REBOOT
                servo.raise_hardware_error(hardware_errors[dxl_id])
        # The server owns the pty from start() on (it closes and reopens it on unplug and replug).
        self._master, self._slave = open_pty(baudrate)
        self._dir = tempfile.mkdtemp(prefix="dxl-twin-")
        self.port = os.path.join(self._dir, "ttyDXL0")
        point_link(self.port, self._slave)
        self._physics = threading.Lock()  # the world side: one caller at a time (never the bus lock)
        self._proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> DxlBusTwin:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def packets(self) -> int:
        """Instruction packets received."""
        return self._shared.packets

    @property
    def priority(self) -> str:
        """The scheduling priority the server got ("none" where the OS refused a higher one)."""
        return self._shared.priority

    def start(self) -> None:
        """Start answering on the pty; returns once the server is up."""
        if self.serve == "thread":
            self._thread = threading.Thread(target=self._serve_here, name="dxl-twin", daemon=True)
            self._thread.start()
        else:
            args = [self._shared.fd, self._master, self._slave, len(self.servos), os.getpid(), self._priority]
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "dtxd.sim.dxl_server", *map(str, args), self.port],
                pass_fds=(self._shared.fd, self._master, self._slave),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                env=env,
                cwd=ROOT,  # `-m` puts the working folder first on sys.path: this project's `sim`
            )
        deadline = time.monotonic() + START_TIMEOUT
        while not self._shared.ready:
            if self._proc is not None and self._proc.poll() is not None:
                raise RuntimeError(f"the servo twin's server on {self.port} exited with {self._proc.returncode}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the servo twin's server on {self.port} did not start in {START_TIMEOUT:.0f} s")
            time.sleep(0.002)
        if self._proc is not None:  # the server has its own copies: only it may close the pty (unplug)
            self._close_fds()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def _serve_here(self) -> None:
        master, slave, self._master, self._slave = self._master, self._slave, -1, -1  # the server's now
        server = BusServer(self._shared, master, slave, self.port)
        self._shared.priority = raise_priority(self._priority)
        self._shared.ready = True
        server.serve()

    def close(self) -> None:
        self._shared.stop = True
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=2.0)
        if self._proc is not None:
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=2.0)
        self._close_fds()  # never started: the pty is still this object's
        shutil.rmtree(self._dir, ignore_errors=True)

    # -- the USB adapter -------------------------------------------------------------------
    def unplug(self, timeout: float = 5.0) -> None:
        """Pull the adapter: the pty closes under its users (I/O errors) and `port` goes away.

        The servos stay powered: they keep their tables, and their Bus Watchdog stops the arm.
        """
        self._link("unplug", "unplugged", timeout)

    def replug(self, timeout: float = 5.0) -> None:
        """Plug the adapter back: a new pty behind the same `port`."""
        self._link("replug", "plugged", timeout)

    @property
    def plugged(self) -> bool:
        return self._shared.link == "plugged"

    def _link(self, ask: str, done: str, timeout: float) -> None:
        self._shared.link = ask
        deadline = time.monotonic() + timeout
        while self._shared.link != done:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the servo twin's server on {self.port} did not {ask} in {timeout:g} s")
            time.sleep(0.002)

    def set_baudrate(self, baudrate: int) -> None:
        """Every servo's Baud Rate (8) as `baudrate` (as powered up: 57600 from the factory); before `start`."""
        baud_index = _baud_index(baudrate)
        if self._proc is not None or self._thread is not None:
            raise RuntimeError("set the servos' baud rate before the bus twin starts")
        for servo in self.servos:
            servo.set("baud_rate", baud_index)
        set_line_speed(self._slave, baudrate)  # what a client that sets no speed finds

    # -- the servos' cables ----------------------------------------------------------------
    def unplug_servo(self, index: int) -> None:
        """Pull servo `index` (construction order: the world's joint) out of the daisy chain: it is off."""
        self.servos[index].set_plugged(False)

    def plug_servo(self, index: int) -> None:
        """Plug servo `index` back in: it powers up with its EEPROM (ID, Baud Rate) as it was."""
        self.servos[index].set_plugged(True)

    def servo(self, dxl_id: int) -> ServoTwin:
        """The servo with this ID (KeyError when there is none)."""
        for s in self.servos:
            if s.dxl_id == dxl_id:
                return s
        raise KeyError(f"no servo with ID {dxl_id} on {self.port}")

    # -- the world side --------------------------------------------------------------------
    def torques(self, velocity: np.ndarray, dt: float) -> np.ndarray:
        """The torque of each joint now (N m), from the servos in construction order."""
        with self._physics:
            return np.array(
                [
                    m.torque(table.read(), float(v), dt)
                    for m, table, v in zip(self.motors, self._shared.tables, velocity, strict=False)
                ]
            )

    def sense(self, angle: np.ndarray, velocity: np.ndarray, torque: np.ndarray) -> None:
        """Give every servo its joint's present motor-side state."""
        with self._physics:
            for m, table, sensor, a, v, t in zip(
                self.motors, self._shared.tables, self._shared.sensors, angle, velocity, torque, strict=False
            ):
                sensor.write(m.sense(table.read(), float(a), float(v), float(t)))


def _baud_index(baudrate: int) -> int:
    """The Baud Rate (8) value of `baudrate` bit/s; ValueError naming the rates there are."""
    rates = {bps: index for index, bps in BAUD_RATES.items()}
    if baudrate not in rates:
        raise ValueError(f"baud rate must be one of {', '.join(map(str, rates))} bit/s, got {baudrate}")
    return rates[baudrate]


def check_ids(ids: tuple[int, ...] | list[int], distinct: bool = True) -> None:
    """Servo IDs a bus can hold: at least one, each 0..252 (253.. are reserved), distinct unless not `distinct`.

    A bus may hold servos that share an ID (factory-new XM430s all answer at ID 1): they collide
    when addressed, and bring-up sets them up one at a time.
    """
    if not ids:
        raise ValueError("no servo IDs given")
    bad = sorted({i for i in ids if not 0 <= i <= 252})
    if bad:
        raise ValueError(f"servo IDs must be 0..252, got {', '.join(map(str, bad))}")
    twice = sorted({i for i in ids if list(ids).count(i) > 1})
    if twice and distinct:
        raise ValueError(f"servo IDs must be distinct, {', '.join(map(str, twice))} given twice")
