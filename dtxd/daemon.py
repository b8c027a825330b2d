"""The dtxd daemon: the wiring around the control task (Zenoh bridge, supervision, status, recorder).

One process. The drivers feed the state cache from their own threads, and a supervisor thread
restarts any driver that fell into ERROR. The control task (`dtxd.runtime.loop`) runs the
paper's control at 15 Hz in a thread of its own on the wall clock; every tick it emits a
record, which the daemon publishes on Zenoh and the recorder stores. Commands from Zenoh arrive
on the asyncio loop and act on the timeline, the pattern and the e-stop, which the task reads
each tick: nothing a client sends runs in the control thread. Every exit path leaves the
servos with torque off.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import torch

from dtxd.bridge import Bridge
from dtxd.commands import CommandError, parse_estop, parse_pattern, parse_target
from dtxd.dataset import DatasetWriter
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.control import DTXNetController
from dtxd.notify import sd_notify
from dtxd.runtime.controllers import DTXNet
from dtxd.runtime.devices import Devices, Supervisor, open_devices, wait_for_sensors
from dtxd.runtime.loop import Controller, ControlTask, Staleness, TickRecord, WallClock
from dtxd.runtime.recorder import Recorder
from dtxd.runtime.robot import DriverRobot, Observation
from dtxd.safety import EstopLatch, Safety, SafetyConfig
from dtxd.timeline import Timeline, TimelineFull, make_pattern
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
    """The running robot: one instance per process. `controller` replaces DTXNET (eval's baselines)."""

    def __init__(self, cfg, sim: bool = False, seed: int = 0, controller: Controller | None = None) -> None:
        self.cfg, self.sim, self.seed = cfg, sim, seed
        default_robot = type(cfg.robot)().id
        self.robot = "sim" if sim and cfg.robot.id == default_robot else cfg.robot.id
        self.checkpoint = Checkpoint(Path(cfg.daemon.model)) if controller is None else None
        self.model_hash = file_hash(Path(cfg.daemon.model)) if controller is None else None
        self.controller = controller or DTXNet(DTXNetController(self.checkpoint, cfg.control))
        self.calibration = cfg.sound.calibration() or (self.checkpoint.calibration if self.checkpoint else None)
        if self.calibration is None:
            raise ValueError("no sound calibration: set [sound] v_thre and v_ref, or give a DTXNET checkpoint")
        self.safety = Safety(SafetyConfig.of(cfg), EstopLatch(state_dir(cfg) / f"estop-{self.robot}.json"))
        self.timeline = Timeline()
        start = cfg.daemon.pattern if cfg.daemon.pattern != "auto" else ("constant" if sim else "off")
        self.pattern = make_pattern(start, cfg.collect.rate, seed)
        self.task: ControlTask | None = None
        self.supervisor: Supervisor | None = None
        self.bridge: Bridge | None = None
        self.devices: Devices | None = None
        self.started = time.monotonic()
        self.tick_listeners: list = []  # called with each TickRecord (eval records runs)
        self._state = ("starting", "")

    # -- what it is doing ------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self.task.mode if self.task is not None and self._state[0] == "run" else self._state[0]

    @property
    def reason(self) -> str:
        return self.task.reason if self.task is not None and self._state[0] == "run" else self._state[1]

    @property
    def counters(self) -> dict:
        return self.status()["counters"]

    @property
    def last(self) -> TickRecord | None:
        return self.task.last if self.task is not None else None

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
        if self.task is not None:
            self.task.pattern = self.pattern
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
                d = getattr(self.devices, name)
                drivers[name] = {"state": d.state.value, "error": d.error}
        counters = dataclasses.asdict(self.task.counters) if self.task is not None else {}
        return {
            "robot": self.robot,
            "mode": self.mode,
            "reason": self.reason,
            "sim": self.sim,
            "controller": self.controller.name,
            "model": {
                "path": self.cfg.daemon.model if self.checkpoint else None,
                "type": self.checkpoint.type if self.checkpoint else None,
                "sha256": self.model_hash,
            },
            "pattern": self.pattern.name,
            "estop": self.safety.estopped,
            "pending_targets": len(self.timeline.pending(time.monotonic())),
            "uptime": time.monotonic() - self.started,
            "counters": {
                **counters,
                "watchdog_expiries": getattr(self.task.robot, "watchdog_expiries", 0) if self.task else 0,
                "restarts": self.supervisor.restarts if self.supervisor else 0,
                "commands_rejected": self.bridge.rejected if self.bridge else 0,
                "commands_clamped": self.safety.clamped,
                "commands_braked": self.safety.braked,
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
        halt, failed = threading.Event(), []
        try:
            self.bridge.open()  # first: a second daemon on the same endpoint stops before it opens any device
            if self.safety.estopped:
                log.warning("e-stop engaged (kept in %s): torque off until cleared", self.safety.latch.path)
            with open_devices(self.cfg, self.sim, self.seed) as dev:
                self.devices = dev
                await loop.run_in_executor(None, wait_for_sensors, dev, self.cfg.sound.window)
                with self._supervised(dev), self._recording(dev) as recorder:
                    self.task = self._task(dev, recorder)
                    self._warm_up()
                    gc.collect()  # start-up objects live as long as the process: keep them out of full passes
                    gc.freeze()
                    self._state = ("run", "")
                    log.info("mode run")
                    sd_notify(f"READY=1\nSTATUS=controlling {self.robot} with {self.controller.name}")
                    control = threading.Thread(target=self._control, args=(halt, failed, loop, stop), name="control")
                    control.start()
                    try:
                        await stop.wait()
                    finally:
                        halt.set()
                        await loop.run_in_executor(None, control.join)
            if failed:
                raise failed[0]
        finally:
            gc.unfreeze()  # a process that runs daemons one after another (eval, tests) frees them again
            sd_notify("STOPPING=1")
            self._state = ("stopped", "")
            self.bridge.close()

    def _control(self, halt: threading.Event, failed: list, loop: asyncio.AbstractEventLoop, stop) -> None:
        """The control thread; an exception ends the daemon (with torque off), never silently."""
        try:
            self.task.run(stop=halt)
        except BaseException as exc:
            log.exception("the control task failed")
            failed.append(exc)
            loop.call_soon_threadsafe(stop.set)

    def _task(self, dev: Devices, recorder: Recorder | None) -> ControlTask:
        c, d = self.cfg, self.cfg.daemon
        image = self.checkpoint.image_config if self.checkpoint else c.image
        task = ControlTask(
            DriverRobot(dev, image, self.calibration, c.sound.window),
            self.controller,
            self.safety,
            WallClock(),
            c.collect.rate,
            c.control.T_control,
            timeline=self.timeline,
            pattern=self.pattern,
            staleness=Staleness(d.stale_joints, d.stale_frame, d.stale_audio),
            listeners=[self._publish] + ([recorder] if recorder else []),
        )
        task.on_mode = _log_mode
        return task

    def _warm_up(self) -> None:
        """One plan on a blank observation, so the first real tick does not pay for allocation."""
        motors, T = self.task.robot.motors, self.cfg.control.T_control
        zeros = np.zeros(motors)
        blank = Observation(
            0.0,
            zeros,
            zeros,
            zeros,
            0.0,
            np.zeros((64, 64), np.uint8),
            np.zeros((2, 64, 64), np.float32),
            0.0,
            None,
            0.0,
            0.0,
            0.0,
            0,
        )
        self.controller.step(blank, np.zeros(T), zeros)
        self.controller.reset()

    @contextlib.contextmanager
    def _supervised(self, dev: Devices):
        locks = {dev.bus: dev.bus_lock}
        with Supervisor((dev.bus, dev.camera, dev.mic), self._driver_error, locks) as self.supervisor:
            yield

    def _driver_error(self, source: str, error: str) -> None:
        log.error("%s: %s", source, error)
        self.bridge.publish("error", {"source": source, "error": error, "time": time.time()})

    @contextlib.contextmanager
    def _recording(self, dev: Devices):
        if not self.cfg.daemon.record:
            yield None
            return
        path = Path(self.cfg.daemon.record) / f"run-{self.robot}-{time.strftime('%Y%m%d-%H%M%S')}.zarr"
        path.parent.mkdir(parents=True, exist_ok=True)
        attrs = {"seed": self.seed, "sim": self.sim, "control_rate": self.cfg.collect.rate, "versions": versions()}
        recorder = Recorder(DatasetWriter(path, {**attrs, "calibration": self.calibration.as_dict()}, dev.background))
        try:
            yield recorder
        finally:
            recorder.close()

    def _publish(self, rec: TickRecord, obs: Observation | None) -> None:
        sd_notify("WATCHDOG=1")  # a hung loop stops these and systemd restarts the daemon
        doc = rec.as_dict()
        state_keys = ("time", "tick", "mode", "reason", "angle", "velocity", "torque", "band_peak")
        self.bridge.publish("state", {**{k: doc[k] for k in state_keys}, "o": rec.measured})
        control_keys = ("angle", "velocity", "torque", "band_peak", "hit", "t")
        self.bridge.publish("control", {k: v for k, v in doc.items() if k not in control_keys})
        if rec.hit:
            self.bridge.publish(
                "event/hit", {"time": rec.time, "volume": rec.measured, "band_peak": rec.band_peak, "tick": rec.tick}
            )
        for listener in self.tick_listeners:
            listener(rec)


def _log_mode(mode: str, reason: str) -> None:
    (log.warning if mode in ("safe", "error", "estop") else log.info)(
        "mode %s%s", mode, f": {reason}" if reason else ""
    )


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
    # Safe mode is what the first ticks may see while the sensors catch up after the start.
    while daemon.mode in ("starting", "safe") and not errors and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        if daemon.mode in ("starting", "stopped"):
            raise RuntimeError(f"the daemon did not start: {errors[0] if errors else daemon.mode}")
        yield daemon
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=30)
    if errors:
        raise errors[0]
