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
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from drivers.base import Driver, DriverError, State
from drivers.xm430 import WatchdogExpired
from dtxd.bridge import Bridge
from dtxd.collect import Devices, open_devices, wait_for_sensors
from dtxd.commands import parse_estop, parse_pattern, parse_target
from dtxd.dataset import DatasetWriter, Step
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.control import DTXNetController
from dtxd.notify import sd_notify
from dtxd.perception.image import ImagePipeline
from dtxd.perception.sound import band_peak
from dtxd.safety import Safety, SafetyConfig
from dtxd.timeline import Pattern, Timeline, make_pattern, next_horizon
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
        self.safety = Safety(SafetyConfig.of(cfg))
        self.timeline = Timeline()
        start = cfg.daemon.pattern if cfg.daemon.pattern != "auto" else ("constant" if sim else "off")
        self.pattern: Pattern = make_pattern(start, cfg.collect.rate, seed)
        self.counters = {"ticks": 0, "overruns": 0, "hits": 0, "safe_ticks": 0, "watchdog_expiries": 0, "restarts": 0}
        self.started = time.monotonic()
        self.bridge: Bridge | None = None
        self.devices: Devices | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dtxnet")
        self.last: dict = {}
        self.tick_listeners: list = []  # called with each tick's control record (eval records runs)

    # -- commands (on the event loop) ------------------------------------------------------
    def on_target(self, payload: bytes) -> dict:
        hits = parse_target(payload)
        for h in hits:
            self.timeline.add(h)
        return {"scheduled": len(hits), "pending": len(self.timeline.pending(time.monotonic()))}

    def on_pattern(self, payload: bytes) -> dict:
        cmd = parse_pattern(payload)
        self.pattern = make_pattern(cmd.pattern, self.cfg.collect.rate, cmd.seed)
        log.info("pattern %s (seed %d)", cmd.pattern, cmd.seed)
        return {"pattern": cmd.pattern}

    def on_estop(self, payload: bytes) -> dict:
        cmd = parse_estop(payload)
        self.safety.estopped = cmd.engage
        log.warning("e-stop %s", "ENGAGED: torque off" if cmd.engage else "cleared")
        return {"estop": cmd.engage}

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
            with open_devices(self.cfg, self.sim, self.seed) as dev:
                self.devices = dev
                self.bridge.open()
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
                    asyncio.create_task(self._supervise(d), name=f"supervise {d.name}") for d in (dev.camera, dev.mic)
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
        """Restart a driver that fell into ERROR, every 2 s until it works again."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(0.5)
            if driver.state is not State.ERROR:
                continue
            log.error("%s failed: %s; restarting it", driver.name, driver.error)
            self.bridge.publish("error", {"source": driver.name, "error": driver.error, "time": time.time()})
            try:
                await loop.run_in_executor(None, lambda: (driver.configure(), driver.activate()))
                self.counters["restarts"] += 1
                log.info("%s restarted", driver.name)
            except DriverError as exc:
                log.error("%s restart failed: %s", driver.name, exc)
                await asyncio.sleep(2.0)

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
        inputs_time = math.nan
        recorder = self._recorder(dev)
        next_tick = time.monotonic()
        k = 0
        try:
            while True:
                await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
                t = time.monotonic()
                sd_notify("WATCHDOG=1")  # a hung loop stops these and systemd restarts the daemon
                try:
                    reading = await dev.bus.aread()
                    joints_time = time.monotonic()
                except WatchdogExpired:
                    self.counters["watchdog_expiries"] += 1
                    await loop.run_in_executor(None, dev.bus.rearm)
                    reading, joints_time = await dev.bus.aread(), time.monotonic()
                except DriverError as exc:
                    self._set_mode("error", f"servo bus: {exc}")
                    await asyncio.sleep(1.0)
                    with contextlib.suppress(DriverError):
                        await loop.run_in_executor(None, lambda: (dev.bus.configure(), dev.bus.activate()))
                    next_tick = time.monotonic()
                    continue
                snap = dev.cache.snapshot(t, cfg.sound.window)
                stale = self._stale(snap, joints_time)
                if self.safety.estopped:
                    self._set_mode("estop", "e-stop engaged: torque off until cleared")
                    u = self.safety.safe_command(motors)
                elif stale:
                    self._set_mode("safe", stale)
                    self.counters["safe_ticks"] += 1
                    u = self.safety.safe_command(motors)
                else:
                    self._set_mode("run")
                    u = self.safety.filter(u_next, reading.angle)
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
                    self.bridge.publish("event/hit", {"time": time.time(), "volume": o, "v": v, "tick": k})
                loud = o > 0

                horizon = next_horizon(self.timeline, self.pattern, k, t, period, T)

                started = time.perf_counter()
                result = None
                if self.mode == "run" and mask is not None:
                    joints = np.concatenate([reading.angle, reading.velocity, reading.torque])
                    image = np.concatenate([mask[None].astype(np.float32), flow])
                    result = await loop.run_in_executor(self._pool, self.controller.step, joints, image, horizon)
                    u_next, inputs_time = result.u_send, snap.frame_time
                else:
                    self.controller.reset()
                    u_next, inputs_time = np.zeros(motors), math.nan
                timing = {
                    "compute_ms": 1e3 * (time.perf_counter() - started),
                    "slack_ms": 1e3 * (next_tick + period - time.monotonic()),
                    "sensor_to_command_ms": None if math.isnan(sensor_to_command) else 1e3 * sensor_to_command,
                }
                self._publish(k, reading, u, o, v, horizon, result, timing)
                if recorder is not None:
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
                "angle": reading.angle.tolist(),
                "velocity": reading.velocity.tolist(),
                "torque": reading.torque.tolist(),
                "o": o,
                "v": v,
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
        }
        self.bridge.publish("control", self.last)
        for listener in self.tick_listeners:
            listener(self.last)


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
