"""The hardware bundle: the drivers, active, and the state cache they feed (or their twins with --sim).

The camera is optional: a model that needs no image runs without it (`[d435] enabled = false`,
or an install without pyrealsense2, the `[camera]` extra); see `camera_for`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from dtxd.config import Config
from dtxd.control.background import camera_device
from dtxd.control.background import load as load_background
from dtxd.control.cache import StateCache
from dtxd.drivers import d435
from dtxd.drivers.base import Driver, DriverError, State
from dtxd.drivers.d435 import D435Driver
from dtxd.drivers.mic import MicDriver
from dtxd.drivers.xm430 import XM430Driver

log = logging.getLogger(__name__)
FRAME_WAIT = 2.0  # s to wait for the first camera frame and audio before control starts


@dataclass
class Devices:
    """The drivers, active, and the cache they feed."""

    bus: XM430Driver
    camera: D435Driver | None  # None: running without a camera
    mic: MicDriver
    cache: StateCache
    background: np.ndarray | None  # the empty scene, for the silhouettes; None without a camera
    twins: object | None = None  # the TwinRig under --sim (tests inject faults through it), else None
    bus_lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)  # the control thread or the supervisor

    @property
    def drivers(self) -> tuple[Driver, ...]:
        """The drivers that are open, the bus first."""
        return tuple(d for d in (self.bus, self.camera, self.mic) if d is not None)


def camera_for(cfg: Config, needs_image: bool, records: bool = False, sim: bool = False) -> bool:
    """Whether to open the camera: when the model sees images or the run records them (a dataset holds frames).

    A run that needs the camera refuses to start without one: ValueError for the config
    (`[d435] enabled = false`), DriverError naming the missing extra for the install. A 1-
    that records nothing runs without it on a robot, whether a D435 is plugged in or not. On the
    twin (`sim`), whose scene is always known, it is opened for `dtxd view` too where it can be.
    """
    if not (needs_image or records):
        return sim and cfg.view.rate > 0 and cfg.d435.enabled and d435.rs is not None
    why = "the model sees images" if needs_image else "the run records a dataset, which holds frames"
    if not cfg.d435.enabled:
        raise ValueError(f"[d435] enabled = false, but {why}: enable the camera")
    d435.require_realsense()
    return True


@contextlib.contextmanager
def open_devices(cfg: Config, sim: bool, seed: int, camera: bool = True) -> Iterator[Devices]:
    """Configure and activate the drivers (on the twins with `sim`; the camera only with `camera`); always safe."""
    stack = contextlib.ExitStack()
    with stack:
        xm430_cfg, mic_cfg, device, rig, background = cfg.xm430, cfg.mic, None, None, None
        if sim:
            from dtxd.sim.rig import TwinRig

            rig = stack.enter_context(TwinRig(seed=seed, ids=cfg.xm430.ids, camera=camera))
            xm430_cfg = dataclasses.replace(xm430_cfg, port=rig.bus.port)
            mic_cfg = dataclasses.replace(mic_cfg, device=rig.mic.device_name)
            device, background = (rig.camera.device if camera else None), rig.background
        elif camera:
            device = stack.enter_context(camera_device(cfg.d435))
        cam = D435Driver(cfg.d435, device=device) if camera else None
        dev = Devices(XM430Driver(xm430_cfg), cam, MicDriver(mic_cfg), None, background, rig)
        dev.cache = StateCache(audio_window=dev.mic.window)
        if cam is not None:
            cam.add_listener(dev.cache.on_frame)
        # The bus first: a wrong port is the likeliest mistake. The drivers close before the rig
        # (ExitStack unwinds in reverse), so the twins outlive the drivers talking to them.
        for driver in dev.drivers:
            stack.callback(driver.close)
            driver.configure()
        if cam is not None and dev.background is None:  # after the port's own checks: a wrong port is named first
            dev.background = load_background(cfg)  # the robot's own empty scene; without it nothing is armed
        for driver in dev.drivers:
            driver.activate()
        if sim:
            rig.run_realtime()
        yield dev


def wait_for_sensors(dev: Devices, window: int) -> None:
    """Block until the camera (if any) and the microphone have delivered, or raise DriverError."""
    deadline = time.monotonic() + FRAME_WAIT
    while time.monotonic() < deadline:
        snap = dev.cache.snapshot(time.monotonic(), window)
        seen = snap.frame is not None or dev.camera is None
        if seen and snap.audio is not None and snap.audio.missing == 0:
            return
        time.sleep(0.02)
    what = "no camera frame or not" if dev.camera is not None else "not"
    raise DriverError(f"{what} {window} audio samples within {FRAME_WAIT} s of starting")


class Supervisor:
    """Restarts each driver that fell into ERROR, in a thread of its own; every error and restart is reported.

    One policy for every driver and every program (daemon, collect): check every `poll` s, and
    after a failed restart wait `backoff` s before the next try, doubling up to `max_backoff`
    while the restarts keep failing (an unplugged adapter). A restart closes and reopens the
    driver's device. Whatever a restart or `on_error` raises is reported and retried: the
    thread itself never dies.
    """

    def __init__(
        self,
        drivers: tuple[Driver, ...],
        on_error: Callable[[str, str], None],
        locks: dict[Driver, threading.Lock] | None = None,
        poll: float = 0.1,
        backoff: float = 2.0,
        max_backoff: float = 5.0,
    ) -> None:
        self.drivers, self.on_error, self.poll = drivers, on_error, poll
        self.backoff, self.max_backoff = backoff, max(backoff, max_backoff)
        self.locks = locks or {}  # a driver another thread also recovers (the bus: the control thread re-arms it)
        self.restarts = 0
        self.failed_restarts = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="supervisor", daemon=True)

    @property
    def alive(self) -> bool:
        """Whether the supervising thread runs."""
        return self._thread.is_alive()

    def __enter__(self) -> Supervisor:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _watch(self) -> None:
        retry_at = dict.fromkeys(self.drivers, 0.0)
        failures = dict.fromkeys(self.drivers, 0)
        while not self._stop.wait(self.poll):
            for d in self.drivers:
                if d.state is State.ERROR and time.monotonic() >= retry_at[d]:
                    failures[d] = 0 if self._restart(d) else failures[d] + 1
                    retry_at[d] = time.monotonic() + self._delay(failures[d])

    def _delay(self, failures: int) -> float:
        """Seconds before the next try after `failures` failed restarts in a row."""
        return 0.0 if failures == 0 else min(self.max_backoff, self.backoff * 2.0 ** (failures - 1))

    def _restart(self, driver: Driver) -> bool:
        """One restart; never raises."""
        try:
            with self.locks.get(driver, contextlib.nullcontext()):
                if driver.state is not State.ERROR:  # recovered meanwhile (a re-armed watchdog)
                    return True
                return self._restart_locked(driver)
        except Exception as exc:  # not one of the driver's own errors: a bug, reported all the same
            log.exception("%s: restart failed", driver.name)
            self._report(driver.name, f"restart failed: {type(exc).__name__}: {exc}")
            self.failed_restarts += 1
            return False

    def _restart_locked(self, driver: Driver) -> bool:
        self._report(driver.name, driver.error or "failed")
        try:
            driver.configure()  # from ERROR it closes the device first: a port that came back is reopened
            driver.activate()
        except DriverError as exc:
            self._report(driver.name, f"restart failed: {exc}")
            self.failed_restarts += 1
            return False
        self.restarts += 1
        log.info("%s restarted", driver.name)
        return True

    def _report(self, source: str, error: str) -> None:
        """`on_error`, whose own failure (a transport down) must not stop the supervision."""
        try:
            self.on_error(source, error)
        except Exception:
            log.exception("reporting an error of %s failed: %s", source, error)
