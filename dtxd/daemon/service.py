"""The dtxd daemon: the wiring around the control task (Zenoh bridge, supervision, status, recorder).

One process. The drivers feed the state cache from their own threads, and a supervisor thread
restarts any driver that fell into ERROR. The control task (`dtxd.control.task`) runs the
paper's control at 15 Hz in a thread of its own on the wall clock; every tick it emits a
record, which the daemon publishes on Zenoh and the recorder stores. Commands from Zenoh arrive
on the asyncio loop and act on the timeline, the pattern and the e-stop, which the task reads
each tick: nothing a client sends runs in the control thread. Every exit path leaves the
servos with torque off. Accepted commands are logged like refused ones: the first of a key in
a second as it comes, the rest summed up in one line (`Throttle`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import threading
import time
from pathlib import Path

import torch

from dtxd.config import check_writable, state_dir
from dtxd.control.build import baseline_policy, build_task, driver_robot, dtxnet_policy, safety_for
from dtxd.control.devices import Devices, Supervisor, camera_for, open_devices, wait_for_sensors
from dtxd.control.recorder import Recorder
from dtxd.control.robot import Observation
from dtxd.control.safety import EstopLatch
from dtxd.control.task import Controller, ControlTask, TickRecord, WallClock
from dtxd.control.timeline import Timeline, TimelineFull, make_pattern
from dtxd.daemon import realtime
from dtxd.daemon.bridge import Bridge
from dtxd.daemon.buswait import START_LIMIT, Keepalive, wait_for_bus
from dtxd.daemon.clocks import Clocks, Wall
from dtxd.daemon.logs import Throttle, log_mode
from dtxd.daemon.notify import sd_notify
from dtxd.daemon.status import health, identity
from dtxd.daemon.storage import estop_path, recording
from dtxd.daemon.telemetry import publish_tick
from dtxd.daemon.viewfeed import ViewFeed
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.versions import versions
from dtxd.wire import CommandError, parse_clear, parse_estop, parse_pattern, parse_target

log = logging.getLogger("dtxd")
_SUMMARY = "{n:,} more commands on {key} in the last {s:.1f} s (the last: {last})"


class Daemon:
    """The running robot: one instance per process. `controller` replaces DTXNET (eval's baselines).

    With DTXNET, the image pipeline, the calibration and the control rate are the checkpoint's;
    `override_checkpoint` lets config keys set to other values replace them (dtxd.control.trained).
    """

    def __init__(
        self,
        cfg,
        sim: bool = False,
        seed: int = 0,
        controller: Controller | None = None,
        override_checkpoint: bool = False,
        clock_offset: float = 0.0,
    ) -> None:
        self.cfg, self.sim, self.seed = cfg, sim, seed
        if clock_offset and not sim:
            raise ValueError("--clock-offset shifts the twin's clock: it needs --sim")
        # The daemon's wall clock for commands and telemetry (the twin's may be shifted), and the senders' offsets.
        self.wall = Wall(clock_offset)
        self.clocks = Clocks(self.wall, self._ask)
        # Before anything is armed, as [daemon] record is: a latch that cannot be written would
        # arm the daemon with an e-stop that a crash and a restart lose (issue 33).
        check_writable(state_dir(cfg), "[daemon] state_dir" + ("" if cfg.daemon.state_dir else " (empty: the default)"))
        default_robot = type(cfg.robot)().id
        self.robot = "sim" if sim and cfg.robot.id == default_robot else cfg.robot.id
        if controller is None:
            self.checkpoint = Checkpoint(Path(cfg.daemon.model))
            self.model_hash = file_hash(Path(cfg.daemon.model))
            self.policy = dtxnet_policy(cfg, self.checkpoint, override_checkpoint)
        else:
            self.checkpoint, self.model_hash = None, None
            self.policy = baseline_policy(cfg, controller)
        self.trained, self.controller = self.policy.trained, self.policy.controller
        # Before anything is armed: a run that needs the camera and cannot have it stops here.
        self.camera = camera_for(cfg, self.controller.needs_image, bool(cfg.daemon.record), sim)
        if self.trained.calibration is None:
            raise ValueError("no sound calibration: set [sound] v_thre and v_ref, or give a DTXNET checkpoint")
        self.safety = safety_for(cfg, self.trained, EstopLatch(estop_path(cfg, self.robot)))
        self.timeline = Timeline()
        start = cfg.daemon.pattern if cfg.daemon.pattern != "auto" else ("constant" if sim else "off")
        if self.safety.estopped and start != "off":  # latched: its clear must not start the pattern (ISO 13850)
            log.warning("pattern %s not started: the e-stop is engaged; set one after clearing it", start)
            start = "off"
        self.pattern = make_pattern(start, self.trained.rate, seed)
        self.task: ControlTask | None = None
        self.supervisor: Supervisor | None = None
        self.bridge: Bridge | None = None
        self.devices: Devices | None = None
        self.view: ViewFeed | None = None
        self.recorder: Recorder | None = None
        self._said: dict[int, Throttle] = {}  # log level -> the throttle of accepted commands (made in run)
        self._modes: Throttle | None = None  # the throttle of mode changes (made in run)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.started = time.monotonic()
        self.tick_listeners: list = []  # called with each TickRecord (eval records runs)
        self.observers: list = []  # called with each TickRecord and its Observation (eval's .rrd recordings)
        self._state = ("starting", "")
        self._state_since = self.started
        self.phase_seconds: dict[str, float] = {}  # s spent in each state of the daemon's own before the current one
        self.waited = 0.0  # s waited for the servo bus at start
        self._identity = identity(self)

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

    def _set_state(self, state: str, reason: str = "") -> None:
        """The daemon's own state (starting, waiting, run, stopped), the time spent in the one before counted."""
        now = time.monotonic()
        before = self._state[0]
        self.phase_seconds[before] = self.phase_seconds.get(before, 0.0) + now - self._state_since
        self._state, self._state_since = (state, reason), now

    # -- commands (on the event loop) ------------------------------------------------------
    def on_target(self, payload: bytes) -> dict:
        hits = parse_target(payload, now_wall=self.wall(), offset=self.clocks.offset)
        self._refuse_while_estopped("targets")
        self._resume()
        try:
            self.timeline.schedule(hits)
        except TimelineFull as exc:
            raise CommandError(str(exc)) from None
        pending = self.timeline.count_pending(time.monotonic())
        sender = f" from {hits[0].sender}" if hits[0].sender else ""
        self._say("cmd/target", logging.INFO, f"target: {len(hits)} hit(s) scheduled{sender}, {pending} pending")
        return {"scheduled": len(hits), "pending": pending}

    def on_clear(self, payload: bytes) -> dict:
        """cmd/clear: the clients' hits (all, or one sender's) go; the pattern's stay."""
        cmd = parse_clear(payload)
        cleared = self.timeline.clear_asked(time.monotonic(), cmd.sender)
        whose = f"of {cmd.sender}" if cmd.sender is not None else "of every client"
        self._say("cmd/clear", logging.INFO, f"schedule cleared: {cleared} hit(s) {whose}")
        return {"cleared": cleared, "pending": self.timeline.count_pending(time.monotonic())}

    def on_pattern(self, payload: bytes) -> dict:
        cmd = parse_pattern(payload)
        if cmd.pattern != "off":
            self._refuse_while_estopped(f"pattern {cmd.pattern}")
            self._resume()
        self.pattern = make_pattern(cmd.pattern, self.trained.rate, cmd.seed)
        if self.task is not None:
            self.task.pattern = self.pattern
        self._say("cmd/pattern", logging.INFO, f"pattern {cmd.pattern} (seed {cmd.seed})")
        return {"pattern": cmd.pattern}

    def on_estop(self, payload: bytes) -> dict:
        """cmd/estop. The reply says what is true: `persisted` is whether the file holds it.

        Engaging always engages (in memory if the file cannot be written: then `persisted` is
        false, `error` says why, and the error is published). A clear that cannot be written is
        refused, and the e-stop stays engaged. Engaging also clears the clients' schedule.
        """
        cmd = parse_estop(payload)
        latch = self.safety.latch
        try:
            self.safety.estopped = cmd.engage
        except OSError:  # engaged in memory all the same; a clear that cannot be stored is refused
            if not cmd.engage:
                raise CommandError(f"cannot clear the e-stop, it stays engaged: {latch.error}") from None
            return self._engaged_in_memory(latch.error)
        cleared = self._halt_motion()  # engaged: nothing moves after it; cleared: nothing left to move at once
        if not cmd.engage and self.task is not None:
            self.task.holding = True  # still until a new command
        self._say("cmd/estop", logging.WARNING, "e-stop ENGAGED: torque off" if cmd.engage else "e-stop cleared")
        reply = {"estop": cmd.engage, "persisted": latch.path is not None, "file": str(latch.path or "")}
        return reply | ({"cleared": cleared} if cmd.engage else {})

    def _refuse_while_estopped(self, what: str) -> None:
        """CommandError while the e-stop is engaged: whatever was sent then would start the arm at the clear."""
        if self.safety.estopped:
            raise CommandError(f"the e-stop is engaged: {what} refused; clear it first (`dtxd estop --clear`)")

    def _resume(self) -> None:
        """A new command after the e-stop's clear: the arm moves again."""
        if self.task is not None:
            self.task.holding = False

    def _halt_motion(self) -> int:
        """The pattern off and the schedule empty, the clients' and the pattern's (ISO 13850: a clear
        of the e-stop must not start motion by itself); how many of the clients' hits went."""
        if self.pattern.name != "off":
            log.warning("pattern %s stopped by the e-stop: set one again after clearing it", self.pattern.name)
            self.pattern = make_pattern("off", self.trained.rate)
            if self.task is not None:
                self.task.pattern = self.pattern
        cleared = self.timeline.clear_asked(time.monotonic())
        self.timeline.clear()  # the pattern's hits too
        return cleared

    def _engaged_in_memory(self, error: str) -> dict:
        cleared = self._halt_motion()
        self._say("cmd/estop", logging.ERROR, f"e-stop ENGAGED: torque off, but in memory only: {error}")
        self._publish_error("estop", f"e-stop engaged in memory only (a restart would release it): {error}")
        file = str(self.safety.latch.path)
        return {"estop": True, "persisted": False, "file": file, "error": error, "cleared": cleared}

    def _say(self, key: str, level: int, message: str) -> None:
        """Log an accepted command: at most one line per key and second, the rest summed up."""
        said = self._said.get(min(level, logging.WARNING))  # an error shares the warnings' throttle
        if said is None or said.allow(key, message):
            log.log(level, "%s", message)

    def _publish_error(self, source: str, error: str) -> None:
        if self.bridge is not None:
            self.bridge.publish("error", {"source": source, "error": error, "time": self.wall()})

    def status(self) -> dict:
        """The status document (queryable dtxd/<robot>/status)."""
        return {**self._identity, **health(self)}

    # -- running ---------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Run until `stop` is set; the servos end with torque off whatever happens."""
        torch.set_num_threads(self.cfg.daemon.threads)
        loop = asyncio.get_running_loop()
        handlers = {
            "cmd/target": self.on_target,
            "cmd/pattern": self.on_pattern,
            "cmd/estop": self.on_estop,
            "cmd/clear": self.on_clear,
            "cmd/sync": self.clocks.sync,
        }
        self.bridge = Bridge(self.cfg.zenoh, self.robot, loop, handlers, self.status, wall=self.wall)
        self._said = {level: Throttle(loop, _SUMMARY, level=level) for level in (logging.INFO, logging.WARNING)}
        self._modes = Throttle(loop, "{n:,} more mode changes in the last {s:.1f} s (the last: mode {last})")
        self._loop = loop
        halt, failed = threading.Event(), []
        keepalive = Keepalive(sd_notify)
        try:
            self.bridge.open()  # first: a second daemon on the same endpoint stops before it opens any device
            self._say_estop_at_start()
            if not self.sim:  # the twin's bus is always there; a robot's may answer only after the daemon started
                await self._wait_for_bus(stop, keepalive)
                if stop.is_set():
                    return
            with open_devices(self.cfg, self.sim, self.seed, camera=self.camera) as dev:
                self.devices = dev
                await loop.run_in_executor(None, wait_for_sensors, dev, self.cfg.sound.window)
                self.view = ViewFeed(self.bridge, self.cfg.view)  # the view's frames, from a thread of its own
                with self._supervised(dev), self._recording(dev) as recorder, self.view:
                    self.recorder = recorder
                    self.task = self._task(dev, [self.view, *([recorder] if recorder else []), *self.observers])
                    gc.collect()  # start-up objects live as long as the process: keep them out of full passes
                    gc.freeze()
                    self._set_state("run")
                    keepalive.close()  # the control loop pings the watchdog from its first tick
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
            keepalive.close()
            sd_notify("STOPPING=1")
            self._set_state("stopped")
            for said in [*self._said.values(), self._modes]:
                said.flush()
            self.bridge.close()

    async def _wait_for_bus(self, stop: asyncio.Event, keepalive: Keepalive) -> None:
        """Mode `waiting` until the servo port opens and every servo answers (dtxd.daemon.buswait).

        Waiting, the daemon is up: it answers status with the reason, and tells systemd READY=1
        with the reason as its STATUS=, the watchdog kept by `keepalive` until control runs.
        """

        def waiting(reason: str) -> None:
            self._set_state("waiting", reason)
            sd_notify(f"READY=1\nSTATUS=waiting for the servo bus: {reason}")
            keepalive.start()

        self.waited = await wait_for_bus(self.cfg.xm430, self.cfg.daemon.bus_wait, stop, waiting)
        if self._state[0] == "waiting" and not stop.is_set():
            self._set_state("starting")
            sd_notify("STATUS=starting: the servo bus answers, opening the devices")
            keepalive.limit(START_LIMIT)  # a start that hangs from here on is the watchdog's to end

    def _say_estop_at_start(self) -> None:
        latch = self.safety.latch
        if latch.error:  # an unreadable latch holds the arm: say so where the operator looks
            log.error("e-stop engaged: %s; torque off until the file can be read and the e-stop cleared", latch.error)
            self._publish_error("estop", f"e-stop held engaged: {latch.error}")
        elif self.safety.estopped:
            log.warning("e-stop engaged (kept in %s): torque off until cleared", latch.path)

    def _control(self, halt: threading.Event, failed: list, loop: asyncio.AbstractEventLoop, stop) -> None:
        """The control thread; an exception ends the daemon (with torque off), never silently."""
        try:
            self.scheduling = realtime.enter(self.cfg.daemon.rt_priority)
            self.task.run(stop=halt)
        except BaseException as exc:
            log.exception("the control task failed")
            failed.append(exc)
            loop.call_soon_threadsafe(stop.set)

    def _task(self, dev: Devices, listeners: list) -> ControlTask:
        robot = driver_robot(self.cfg, dev, self.trained)
        task = build_task(
            self.cfg,
            robot,
            WallClock(self.clocks.reference),  # two arms synced to one player tick together
            self.policy,
            safety=self.safety,
            timeline=self.timeline,
            pattern=self.pattern,
            listeners=[self._publish, *listeners],
        )
        task.on_mode = self._mode_changed
        return task

    def _mode_changed(self, mode: str, reason: str) -> None:
        """On the control thread: the line is the loop's to write, throttled (e-stop toggles flip it every tick)."""
        if self._loop is None:
            log_mode(mode, reason)
            return
        with contextlib.suppress(RuntimeError):  # the loop is gone: the daemon has stopped
            self._loop.call_soon_threadsafe(self._say_mode, mode, reason)

    def _say_mode(self, mode: str, reason: str) -> None:
        if mode == "estop":  # also when the task engaged it (torque turned off under it)
            self._halt_motion()
        if self._modes is None or self._modes.allow("mode", f"{mode}{': ' + reason if reason else ''}"):
            log_mode(mode, reason)

    @contextlib.contextmanager
    def _supervised(self, dev: Devices):
        locks = {dev.bus: dev.bus_lock}
        with Supervisor(dev.drivers, self._driver_error, locks) as self.supervisor:
            yield

    def _driver_error(self, source: str, error: str) -> None:
        log.error("%s: %s", source, error)
        self._publish_error(source, error)

    def _recording(self, dev: Devices) -> contextlib.AbstractContextManager[Recorder | None]:
        t = self.trained
        attrs = {"seed": self.seed, "sim": self.sim, "control_rate": t.rate, "calibration": t.calibration.as_dict()}
        attrs["versions"] = versions()
        return recording(self.cfg.daemon.record, self.robot, attrs, dev.background, self._recording_failed)

    def _recording_failed(self, error: str) -> None:
        """The recorder stopped (on the control thread): control goes on, and everyone is told."""
        log.error("recording stopped, control goes on: %s", error)
        self._publish_error("recorder", f"recording stopped: {error}")

    async def _ask(self, key: str, payload: bytes, timeout: float):
        """A query of a clock for `Clocks`, through the bridge (on the loop)."""
        return await self.bridge.ask(key, payload, timeout) if self.bridge is not None else None

    def _publish(self, rec: TickRecord, obs: Observation | None) -> None:
        sd_notify("WATCHDOG=1")  # a hung loop stops these and systemd restarts the daemon
        if self.wall.injected:  # the twin's shifted clock: the tick's UNIX time as this daemon's clock reads it
            rec = dataclasses.replace(rec, time=rec.time + self.wall.injected)
        publish_tick(self.bridge, rec)
        for listener in self.tick_listeners:
            listener(rec)
