"""`dtxd collect`: the paper's random-torque babbling, recorded through the real drivers.

On the robot the drivers talk to the hardware; with `--sim` they talk to the twins of a
`TwinRig` that runs the world in real time. Either way the loop is the same: every 1/15 s
(absolute deadlines) read the servos, take the newest camera frame and the audio window that
ends at the tick, turn them into DTXNET's inputs, choose the next random torque, send it and
record the step. Overruns are counted; the loop skips ahead and never bursts.

SIGTERM and SIGINT stop it cleanly, as they stop the daemon: the loop ends after the current
step, the dataset is flushed and closed with its counters, torque goes off and the drivers and
twins close (the microphone twin's temporary directory with them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.base import DriverError
from drivers.d435 import D435Driver
from drivers.mic import MicDriver
from drivers.xm430 import WatchdogExpired, XM430Driver
from dtxd.babble import RandomTorque
from dtxd.cache import StateCache
from dtxd.config import Config
from dtxd.dataset import DatasetWriter, Step
from dtxd.perception.image import ImagePipeline
from dtxd.perception.sound import band_peak
from dtxd.versions import versions

log = logging.getLogger(__name__)
FRAME_WAIT = 2.0  # s the loop waits for the first camera frame and audio before it starts


@dataclass
class Devices:
    """The three drivers, active, and the cache they feed."""

    bus: XM430Driver
    camera: D435Driver
    mic: MicDriver
    cache: StateCache
    background: np.ndarray
    twins: object | None = None  # the TwinRig under --sim (tests inject faults through it), else None


@contextlib.contextmanager
def open_devices(cfg: Config, sim: bool, seed: int, background: np.ndarray | None = None) -> Iterator[Devices]:
    """Configure and activate the drivers (on the twins with `sim`); always leave them safe."""
    stack = contextlib.ExitStack()
    with stack:
        xm430_cfg, d435_cfg, mic_cfg, device, rig = cfg.xm430, cfg.d435, cfg.mic, None, None
        if sim:
            from sim.rig import TwinRig

            rig = stack.enter_context(TwinRig(seed=seed, ids=cfg.xm430.ids))
            xm430_cfg = dataclasses.replace(xm430_cfg, port=rig.bus.port)
            mic_cfg = dataclasses.replace(mic_cfg, device=rig.mic.device_name)
            device, background = rig.camera.device, rig.background
        bus, camera, mic = XM430Driver(xm430_cfg), D435Driver(d435_cfg, device=device), MicDriver(mic_cfg)
        cache = StateCache(audio_window=mic.window)
        camera.add_listener(cache.on_frame)
        # The bus first: a wrong port is the likeliest mistake. The drivers close before the rig
        # (ExitStack unwinds in reverse), so the twins outlive the drivers talking to them.
        for driver in (bus, camera, mic):
            stack.callback(driver.close)
            driver.configure()
        if background is None:
            raise DriverError("no background frame: the empty-scene picture is needed for the silhouettes")
        for driver in (bus, camera, mic):
            driver.activate()
        if sim:
            rig.run_realtime()
        yield Devices(bus, camera, mic, cache, background, rig)


def wait_for_sensors(dev: Devices, window: int) -> None:
    """Block until the camera and the microphone have delivered, or raise DriverError."""
    deadline = time.monotonic() + FRAME_WAIT
    while time.monotonic() < deadline:
        snap = dev.cache.snapshot(time.monotonic(), window)
        if snap.frame is not None and snap.audio is not None and snap.audio.missing == 0:
            return
        time.sleep(0.02)
    raise DriverError(f"no camera frame or not {window} audio samples within {FRAME_WAIT} s of starting")


def collect(
    cfg: Config,
    out: Path,
    sim: bool,
    steps: int | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
) -> Path:
    """Record `steps` of random torque into a new dataset at `out`; returns its path."""
    c = cfg.collect
    steps = steps or c.steps
    rng = np.random.default_rng(c.seed)
    babble = RandomTorque(cfg.babble, rng)
    calibration = cfg.sound.calibration()
    period = 1.0 / c.rate
    attrs = {
        "seed": c.seed,
        "sim": sim,
        "control_rate": c.rate,
        "config": json_safe(dataclasses.asdict(cfg)),
        "calibration": calibration.as_dict() if calibration else None,
        "raw_every": c.raw_every,
        "versions": versions(),
    }
    stats = {"overruns": 0, "hits": 0, "watchdog_expiries": 0, "bus_restarts": 0}
    done = 0
    with StopSignals() as stop, open_devices(cfg, sim, c.seed) as dev:
        pipeline = ImagePipeline(dev.background, cfg.image)
        writer = DatasetWriter(out, attrs, dev.background)
        t0 = next_tick = time.monotonic()
        last_frame_seq, mask, flow = -1, None, None
        loud = False
        try:
            if not stop.received:
                wait_for_sensors(dev, cfg.sound.window)
                t0 = next_tick = time.monotonic()
            for k in range(steps):
                if stop.received:
                    break
                now = time.monotonic()
                if now < next_tick:
                    time.sleep(next_tick - now)
                reading = _read_bus(dev.bus, stats)
                if reading is None:  # the bus failed and was restarted: this step is lost
                    next_tick = time.monotonic() + period
                    continue
                snap = dev.cache.snapshot(time.monotonic(), cfg.sound.window)
                if snap.frame.seq != last_frame_seq:
                    mask, flow = pipeline(snap.frame.value.image)
                    last_frame_seq = snap.frame.seq
                v = band_peak(snap.audio.samples, cfg.mic.sample_rate)
                o = float(calibration.task_state(v)) if calibration else math.nan
                u = babble(reading.angle)
                dev.bus.write(u)
                raw = snap.frame.value.image if k % c.raw_every == 0 else None
                writer.append(
                    Step(snap.t - t0, reading.angle, reading.velocity, reading.torque, u, mask, flow, o, v), raw
                )
                now_loud = calibration is not None and o > 0
                stats["hits"] += int(now_loud and not loud)
                loud = now_loud
                next_tick += period
                if time.monotonic() > next_tick:
                    skipped = math.floor((time.monotonic() - next_tick) / period) + 1
                    stats["overruns"] += skipped
                    next_tick += skipped * period
                done = k + 1
                if progress is not None:
                    progress(k + 1, steps, stats)
        finally:
            if stop.received:
                if progress is not None:
                    sys.stderr.write("\n")  # end the progress line before the log lines
                log.warning("%s received: collection stopped after %d of %d steps", stop.received, done, steps)
            try:
                for key in ("overruns", "watchdog_expiries", "bus_restarts", "hits"):
                    writer.set_attr(key, stats[key])
            finally:
                writer.close()
            log.info("dataset %s closed with %d steps", out, writer.n_steps)
    return out


class StopSignals:
    """SIGTERM and SIGINT set `received` (the signal's name) instead of ending the process.

    The collection loop checks it every step, so it stops between steps and everything is
    closed in order. The handlers before are restored on exit; outside the main thread (where
    Python cannot install handlers) this does nothing.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: object) -> None:
        self.received = signal.Signals(signum).name  # only a flag: the loop logs and stops

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def json_safe(value: object) -> object:
    """Tuples to lists, recursively (Zarr attributes are JSON)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


MAX_BUS_RESTARTS = 5


def _read_bus(bus: XM430Driver, stats: dict):
    """One read; a stalled loop re-arms the watchdog, a failed bus is restarted (both counted)."""
    try:
        return bus.read()
    except WatchdogExpired as exc:  # the loop stalled and the servos stopped themselves
        log.warning("%s; re-arming and going on", exc)
        stats["watchdog_expiries"] += 1
        bus.rearm()
        return bus.read()
    except DriverError as exc:
        stats["bus_restarts"] += 1
        if stats["bus_restarts"] > MAX_BUS_RESTARTS:
            raise
        log.warning("%s; restarting the bus (%d of %d)", exc, stats["bus_restarts"], MAX_BUS_RESTARTS)
        bus.configure()
        bus.activate()
        return None


def print_progress(done: int, total: int, stats: dict) -> None:
    """A one-line progress bar on stderr."""
    if done % 15 and done != total:
        return
    width = 30
    filled = width * done // total
    bar = "#" * filled + "-" * (width - filled)
    sys.stderr.write(f"\rcollect [{bar}] {done}/{total} steps, {stats['hits']} hits, {stats['overruns']} overruns")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()
