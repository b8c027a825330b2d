"""The dtxd daemon: drivers, state cache, fixed-rate DTXNET control, Zenoh bridge, recorder.

One asyncio process. The drivers feed the state cache from their own threads; a supervisor
task per driver restarts one that fell into ERROR. The control task ticks at 15 Hz with
absolute deadlines (read -> update -> write, as ros2_control does): read the servos, take a
snapshot, send the command computed in the previous period (u_opt(i=1), through the safety
layer), run the DTXNET optimisation for the next one in a worker thread, publish. A stale
source puts the daemon in safe mode until the data is fresh again; an e-stop holds zero
torque until it is cleared. Every exit path leaves the servos with torque off.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from drivers.base import Driver, DriverError, State
from drivers.xm430 import TorqueDisabled, WatchdogExpired
from dtxd.bridge import Bridge
from dtxd.collect import Devices, open_devices, wait_for_sensors
from dtxd.commands import CommandError, parse_estop, parse_pattern, parse_target
from dtxd.dataset import DatasetWriter, Step
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.control import DTXNetController, NonFiniteError
from dtxd.notify import sd_notify
from dtxd.perception.image import ImagePipeline
from dtxd.perception.sound import band_peak
from dtxd.safety import EstopLatch, Safety, SafetyConfig, excursion
from dtxd.timeline import Pattern, Timeline, TimelineFull, make_pattern, next_horizon
from dtxd.versions import versions

log = logging.getLogger("dtxd")


class ModeFilter(logging.Filter):
    """Adds the robot id and the daemon's mode to every log record."""

    def __init__(self, daemon: Daemon) -> None:
        super().__init__()
        self.daemon = daemon

    def filter(self, record: logging.LogRecord) -> bool:
        record.robot, record.mode = self.daemon.robot, self.daemon.mode
        return True


class Daemon:
    """The running robot: one instance per process."""

    def __init__(self, cfg, sim: bool = False, seed: int = 0) -> None:
        self.cfg, self.sim, self.seed = cfg, sim, seed
        default_robot = type(cfg.robot)().id
        self.robot = "sim" if sim and cfg.robot.id == default_robot else cfg.robot.id
        self.mode = "starting"
        self.reason = ""
        self.checkpoint = Checkpoint(Path(cfg.daemon.model))
        self.model_hash = file_hash(Path(cfg.daemon.model))
        self.controller = DTXNetController(self.checkpoint, cfg.control)
        self.calibration = cfg.sound.calibration() or self.checkpoint.calibration
        self.safety = Safety(SafetyConfig.of(cfg), EstopLatch(state_dir(cfg) / f"estop-{self.robot}.json"))
        self.timeline = Timeline()
        start = cfg.daemon.pattern if cfg.daemon.pattern != "auto" else ("constant" if sim else "off")
        self.pattern: Pattern = make_pattern(start, cfg.collect.rate, seed)
        self.counters = {
            "ticks": 0,
            "overruns": 0,
            "hits": 0,
            "safe_ticks": 0,
            "error_ticks": 0,
            "watchdog_expiries": 0,
            "restarts": 0,
            "driver_errors": 0,
        }
        self.worst_excursion = 0.0  # rad past a soft limit, the furthest seen
        self.started = time.monotonic()
        self.bridge: Bridge | None = None
        self.devices: Devices | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dtxnet")
        self.last: dict = {}
        self.tick_listeners: list = []  # called with each tick's control record (eval records runs)

    # -- commands (on the event loop) ------------------------------------------------------
    def on_target(self, payload: bytes) -> dict:
        hits = parse_target(payload)
        try:
            self.timeline.schedule(hits)
        except TimelineFull as exc:
            raise CommandError(str(exc)) from None
        return {"scheduled": len(hits), "pending": len(self.timeline.pending(time.monotonic()))}

    def on_pattern(self, payload: bytes) -> dict:
        cmd = parse_pattern(payload)
        self.pattern = make_pattern(cmd.pattern, self.cfg.collect.rate, cmd.seed)
        log.info("pattern %s (seed %d)", cmd.pattern, cmd.seed)
        return {"pattern": cmd.pattern}

    def on_estop(self, payload: bytes) -> dict:
        cmd = parse_estop(payload)
        try:
            self.safety.estopped = cmd.engage
        except OSError as exc:  # engaged in memory all the same; a clear that cannot be stored is refused
            log.error("e-stop file %s: %s", self.safety.latch.path, exc)
            if not cmd.engage:
                raise CommandError(f"cannot clear the e-stop: {self.safety.latch.path}: {exc}") from None
        log.warning("e-stop %s", "ENGAGED: torque off" if cmd.engage else "cleared")
        return {"estop": cmd.engage, "persisted": str(self.safety.latch.path)}

    def status(self) -> dict:
        """The status document (queryable dtxd/<robot>/status)."""
        drivers = {}
        if self.devices is not None:
            for name in ("bus", "camera", "mic"):
                d: Driver = getattr(self.devices, name)
                drivers[name] = {"state": d.state.value, "error": d.error}
        return {
            "robot": self.robot,
            "mode": self.mode,
            "reason": self.reason,
            "sim": self.sim,
            "model": {"path": self.cfg.daemon.model, "type": self.checkpoint.type, "sha256": self.model_hash},
            "pattern": self.pattern.name,
            "estop": self.safety.estopped,
            "pending_targets": len(self.timeline.pending(time.monotonic())),
            "uptime": time.monotonic() - self.started,
            "counters": {
                **self.counters,
                "commands_rejected": self.bridge.rejected if self.bridge else 0,
                "commands_clamped": self.safety.clamped,
                "commands_braked": self.safety.braked,
                "worst_excursion_rad": self.worst_excursion,
            },
            "drivers": drivers,
            "control": dataclasses.asdict(self.cfg.control),
            "versions": versions(),
        }

    # -- running ---------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Run until `stop` is set; the servos end with torque off whatever happens."""
        torch.set_num_threads(self.cfg.daemon.threads)
        loop = asyncio.get_running_loop()
        handlers = {"cmd/target": self.on_target, "cmd/pattern": self.on_pattern, "cmd/estop": self.on_estop}
        self.bridge = Bridge(self.cfg.zenoh, self.robot, loop, handlers, self.status)
        try:
            self.bridge.open()  # first: a second daemon on the same endpoint stops before it opens any device
            if self.safety.estopped:
                log.warning("e-stop engaged (kept in %s): torque off until cleared", self.safety.latch.path)
            with open_devices(self.cfg, self.sim, self.seed) as dev:
                self.devices = dev
                await asyncio.get_running_loop().run_in_executor(None, wait_for_sensors, dev, self.cfg.sound.window)
                self._warm_up()
                # Start-up objects (model, twins, drivers) live as long as the process: keep them out of
                # the collector's full passes, which would otherwise grow into a stall of the loop.
                gc.collect()
                gc.freeze()
                self._set_mode("run")
                sd_notify(f"READY=1\nSTATUS=controlling {self.robot} with DTXNET {self.checkpoint.type}")
                tasks = [asyncio.create_task(self._control(dev), name="control")]
                tasks += [
                    asyncio.create_task(self._supervise(d), name=f"supervise {d.name}")
                    for d in (dev.bus, dev.camera, dev.mic)
                ]
                stopper = asyncio.create_task(stop.wait())
                done, _ = await asyncio.wait([*tasks, stopper], return_when=asyncio.FIRST_COMPLETED)
                for t in tasks:
                    t.cancel()
                for t in done:
                    if t is not stopper and t.exception() is not None:
                        raise t.exception()
                await asyncio.gather(*tasks, return_exceptions=True)
        finally:
            gc.unfreeze()  # a process that runs daemons one after another (eval, tests) frees them again
            sd_notify("STOPPING=1")
            self._set_mode("stopped")
            self.bridge.close()
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _warm_up(self) -> None:
        """One optimisation on dummy inputs, so the first real tick does not pay for allocation."""
        m = self.checkpoint.model.config
        self.controller.step(
            np.zeros(m.joint_dim), np.zeros((3, 64, 64), np.float32), np.zeros(self.cfg.control.T_control)
        )
        self.controller.reset()

    def _set_mode(self, mode: str, reason: str = "") -> None:
        if (mode, reason) != (self.mode, self.reason):
            self.mode, self.reason = mode, reason
            (log.warning if mode in ("safe", "error") else log.info)("mode %s%s", mode, f": {reason}" if reason else "")

    async def _supervise(self, driver: Driver) -> None:
        """Restart a driver that fell into ERROR, every 2 s until it works again; each error is published."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(0.1 if driver is self.devices.bus else 0.5)
            if driver.state is not State.ERROR:
                continue
            self._driver_error(driver.name, driver.error)
            try:
                await loop.run_in_executor(None, lambda: (driver.configure(), driver.activate()))
                self.counters["restarts"] += 1
                log.info("%s restarted", driver.name)
            except DriverError as exc:
                self._driver_error(driver.name, f"restart failed: {exc}")
                await asyncio.sleep(2.0)

    def _driver_error(self, source: str, error: str) -> None:
        self.counters["driver_errors"] += 1
        log.error("%s: %s", source, error)
        self.bridge.publish("error", {"source": source, "error": error, "time": time.time()})

    def _stale(self, snap, joints_time: float) -> str:
        c = self.cfg.daemon
        reasons = []
        if snap.t - joints_time > c.stale_joints:
            reasons.append("servo data")
        if snap.frame_age > c.stale_frame:
            reasons.append(f"camera frame ({snap.frame_age:.2f} s old)")
        if snap.audio is None or snap.audio.age > c.stale_audio or snap.audio.missing:
            reasons.append("audio")
        return ", ".join(reasons) + " stale" if reasons else ""

    async def _control(self, dev: Devices) -> None:
        """The paper's control phase at a fixed rate with absolute deadlines."""
        cfg, loop = self.cfg, asyncio.get_running_loop()
        period, T = 1.0 / cfg.collect.rate, cfg.control.T_control
        pipeline = ImagePipeline(dev.background, cfg.image)
        motors = len(cfg.xm430.ids)
        u_next, mask, flow, frame_seq, loud = np.zeros(motors), None, None, -1, False
        inputs_time, model_error = math.nan, ""
        recorder = self._recorder(dev)
        next_tick = time.monotonic()
        k = 0
        try:
            while True:
                await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
                t = time.monotonic()
                sd_notify("WATCHDOG=1")  # a hung loop stops these and systemd restarts the daemon
                reading, joints_time = await self._read_bus(dev.bus)
                snap = dev.cache.snapshot(t, cfg.sound.window)
                u = self.safety.safe_command(motors)
                if reading is None:
                    self._set_mode("error", f"servo bus: {dev.bus.error or 'restarting'}")
                    self.counters["error_ticks"] += 1
                else:
                    self.worst_excursion = max(self.worst_excursion, excursion(reading.angle, self.safety.config))
                    u = self._command(u_next, reading, self._stale(snap, joints_time), model_error)
                    await dev.bus.awrite(u)
                # In run mode the command just written was computed from the frame captured at inputs_time.
                sensor_to_command = time.monotonic() - inputs_time if self.mode == "run" else math.nan

                if snap.frame is not None and snap.frame.seq != frame_seq:
                    mask, flow = pipeline(snap.frame.value.image)
                    frame_seq = snap.frame.seq
                v = band_peak(snap.audio.samples, cfg.mic.sample_rate) if snap.audio is not None else 0.0
                o = float(self.calibration.task_state(v))
                if o > 0 and not loud:
                    self.counters["hits"] += 1
                    self.bridge.publish("event/hit", {"time": time.time(), "volume": o, "band_peak": v, "tick": k})
                loud = o > 0

                horizon = next_horizon(self.timeline, self.pattern, k, t, period, T)

                started = time.perf_counter()
                result, model_error = None, ""
                if self.mode in ("run", "error") and reading is not None and mask is not None:
                    joints = np.concatenate([reading.angle, reading.velocity, reading.torque])
                    image = np.concatenate([mask[None].astype(np.float32), flow])
                    try:
                        result = await loop.run_in_executor(self._pool, self.controller.step, joints, image, horizon)
                        u_next, inputs_time = result.u_send, snap.frame_time
                    except NonFiniteError as exc:
                        model_error = f"DTXNET: {exc}"
                if result is None:
                    self.controller.reset()
                    u_next, inputs_time = np.zeros(motors), math.nan
                timing = {
                    "compute_ms": 1e3 * (time.perf_counter() - started),
                    "slack_ms": 1e3 * (next_tick + period - time.monotonic()),
                    "sensor_to_command_ms": None if math.isnan(sensor_to_command) else 1e3 * sensor_to_command,
                }
                self._publish(k, reading, u, o, v, horizon, result, timing)
                if recorder is not None and reading is not None:
                    recorder.append(Step(t, reading.angle, reading.velocity, reading.torque, u, mask, flow, o, v))
                k += 1
                self.counters["ticks"] = k
                next_tick += period
                if time.monotonic() > next_tick:  # overrun: count it and skip ahead, never burst
                    skipped = math.floor((time.monotonic() - next_tick) / period) + 1
                    self.counters["overruns"] += skipped
                    next_tick += skipped * period
        finally:
            if recorder is not None:
                recorder.close()

    async def _read_bus(self, bus) -> tuple[object | None, float]:
        """This tick's servo reading and its time; None while the bus is in ERROR (its supervisor restarts it)."""
        if bus.state is not State.ACTIVE:
            return None, math.nan
        try:
            return await bus.aread(), time.monotonic()
        except WatchdogExpired:
            self.counters["watchdog_expiries"] += 1
            await asyncio.get_running_loop().run_in_executor(None, bus.rearm)
            return await bus.aread(), time.monotonic()
        except DriverError as exc:
            if isinstance(exc, TorqueDisabled):  # someone turned it off on purpose: hold until a person clears
                self.safety.estopped = True
                log.error("%s; e-stop engaged: torque stays off until `dtxd estop --clear`", exc)
            if bus.state is not State.ERROR:
                bus.fail(str(exc))
            return None, math.nan

    def _command(self, u_next: np.ndarray, reading, stale: str, model_error: str) -> np.ndarray:
        """This tick's mode and the command it sends: e-stop, then stale sensors, then a model fault, then run."""
        motors = len(u_next)
        if self.safety.estopped:
            self._set_mode("estop", "e-stop engaged: torque off until cleared")
            return self.safety.safe_command(motors)
        if stale:
            self._set_mode("safe", stale)
            self.counters["safe_ticks"] += 1
            return self.safety.safe_command(motors)
        if model_error:
            self._set_mode("error", model_error)
            self.counters["error_ticks"] += 1
            return self.safety.safe_command(motors)
        self._set_mode("run")
        return self.safety.filter(u_next, reading.angle, reading.velocity)

    def _recorder(self, dev: Devices) -> DatasetWriter | None:
        if not self.cfg.daemon.record:
            return None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = Path(self.cfg.daemon.record) / f"run-{self.robot}-{stamp}.zarr"
        path.parent.mkdir(parents=True, exist_ok=True)
        attrs = {"seed": self.seed, "sim": self.sim, "control_rate": self.cfg.collect.rate, "versions": versions()}
        return DatasetWriter(path, {**attrs, "calibration": self.calibration.as_dict()}, dev.background)

    def _publish(self, k, reading, u, o, v, horizon, result, timing: dict) -> None:
        now = time.time()
        self.bridge.publish(
            "state",
            {
                "time": now,
                "tick": k,
                "mode": self.mode,
                "reason": self.reason,
                "angle": reading.angle.tolist() if reading is not None else None,
                "velocity": reading.velocity.tolist() if reading is not None else None,
                "torque": reading.torque.tolist() if reading is not None else None,
                "o": o,
                "band_peak": v,
            },
        )
        self.last = {
            "time": now,
            "tick": k,
            "target": horizon.tolist(),
            "predicted": result.o_pred.tolist() if result is not None else None,
            "measured": o,
            "command": u.tolist(),
            "loss": result.loss if result is not None else None,
            **timing,
            "overruns": self.counters["overruns"],
            "mode": self.mode,
            "reason": self.reason,
        }
        self.bridge.publish("control", self.last)
        for listener in self.tick_listeners:
            listener(self.last)


def state_dir(cfg) -> Path:
    """Where the daemon keeps what must survive a restart (the e-stop).

    [daemon] state_dir, else systemd's $STATE_DIRECTORY (StateDirectory=dtxd: /var/lib/dtxd), else
    $XDG_STATE_HOME/dtxd (~/.local/state/dtxd).
    """
    if cfg.daemon.state_dir:
        return Path(cfg.daemon.state_dir)
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    return Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "dtxd"


@contextlib.contextmanager
def running_in_thread(daemon: Daemon, start_timeout: float = 120.0):
    """Run the daemon on an event loop of its own in a thread; yield once it controls, stop on exit."""
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            loop.run_until_complete(daemon.run(stop))
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=serve, name="dtxd-daemon", daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout
    while daemon.mode != "run" and not errors and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        if daemon.mode != "run":
            raise RuntimeError(f"the daemon did not start: {errors[0] if errors else daemon.mode}")
        yield daemon
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=30)
    if errors:
        raise errors[0]
