"""The control task: read -> write -> update at a fixed rate, on a wall clock or in lockstep.

This is the one control loop of dtxd; the daemon, `dtxd collect`, `dtxd eval` and the oracle
all run it. Each tick (paper Sec. II-D):
  read    the robot's observation at the tick (servos, newest frame, audio window ending now);
  write   the command planned in the previous period (u_opt(i=1)), through the safety layer,
          or what the mode holds (zero torque in safe, estop and error);
  update  the controller plans the next period from this observation and the target horizon,
          while the command just written is being applied.
A tick that ends past its deadline is an overrun: counted, and the loop skips ahead rather
than burst. Every tick emits one `TickRecord` to the listeners, whatever the mode.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from dtxd.control.robot import BusFault, Observation, Robot
from dtxd.control.safety import Safety, excursion
from dtxd.control.timeline import Pattern, Timeline, next_horizon
from dtxd.dtxnet.step import ControlStep, NonFiniteError
from dtxd.perception.task import onsets

log = logging.getLogger(__name__)
RANGE_HINT = " (a wrong [xm430] zero_position, a servo's Homing Offset or an encoder fault)"


class Controller(Protocol):
    """Plans the command of the next period from an observation and the targets."""

    name: str
    needs_image: bool  # whether it can plan before the first camera frame arrives

    def reset(self) -> None:
        """Forget the plan (the start of a run, or a pause in control)."""
        ...

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        """The plan; `applied` is the command being applied during this period (u_opt(i=0))."""
        ...


SLEW = 0.1  # of a period: the most a tick moves toward the reference grid per tick (no burst, no stall)


@dataclass
class WallClock:
    """Host monotonic time: real time, through the drivers.

    Its ticks are phase-locked to the multiples of the period on a reference clock (UNIX time by
    default; a daemon's reference is the last synced sender's clock). Two arms on one reference
    then tick together, so that a note asked of both lands on the same tick of each.
    """

    reference: Callable[[], float] = time.time
    lockstep = False

    def now(self) -> float:
        return time.monotonic()

    def wait_until(self, t: float) -> None:
        time.sleep(max(0.0, t - time.monotonic()))

    def align(self, t: float, period: float) -> float:
        """Tick time t moved toward the nearest multiple of `period` on the reference, by at most SLEW of it."""
        behind = (t + self.reference() - time.monotonic() + period / 2) % period - period / 2
        return t - max(-SLEW * period, min(SLEW * period, behind))


class LockstepClock:
    """Simulated time that moves one period per tick, as fast as the computer allows."""

    lockstep = True

    def __init__(self, start: float = 0.0) -> None:
        self._t = start

    def now(self) -> float:
        return self._t

    def wait_until(self, t: float) -> None:
        self._t = max(self._t, t)

    def align(self, t: float, period: float) -> float:
        """Lockstep ticks are the grid itself."""
        return t


@dataclass(frozen=True)
class Staleness:
    """The oldest data the task controls with; older puts it in safe mode (zero torque)."""

    joints: float = 0.25  # s
    frame: float = 0.3  # s
    audio: float = 0.25  # s

    def judge(self, obs: Observation) -> str:
        """Why the observation is too old to control with ('' when it is fresh)."""
        reasons = []
        if obs.t - obs.joints_time > self.joints:
            reasons.append("servo data")
        if obs.frame_age > self.frame:
            reasons.append(f"camera frame ({obs.frame_age:.2f} s old)")
        if obs.audio_age > self.audio or obs.audio_missing:
            reasons.append("audio")
        return ", ".join(reasons) + " stale" if reasons else ""


@dataclass(frozen=True)
class TickRecord:
    """What one tick did: the daemon publishes it, the recorder stores it, eval scores it."""

    tick: int
    t: float  # s on the task's clock
    time: float  # UNIX s of the tick (its read), on the host clock
    mode: str  # run, safe, estop, error
    reason: str
    angle: list[float] | None  # None when the servos gave nothing
    velocity: list[float] | None
    torque: list[float] | None
    command: list[float]  # N m written this tick
    measured: float  # o
    band_peak: float  # v
    hit: bool  # a hit onset this tick (dtxd.perception.task.onsets: from silence, or on a ringing drum)
    target: list[float]  # the horizon o_target(1..T_control)
    predicted: list[float] | None  # the plan's o(1..T_control); None when nothing was planned
    loss: float | None
    compute_ms: float
    slack_ms: float  # time left before the next deadline
    sensor_to_command_ms: float | None  # capture of the frame the command came from -> its write
    overruns: int
    excursion_rad: float  # how far past a soft limit the arm was
    servos: dict | None = None  # temperature, input voltage, hardware errors (drivers.xm430_health); None: no bus

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Counters:
    """What the task has counted since it started."""

    ticks: int = 0
    overruns: int = 0
    hits: int = 0
    safe_ticks: int = 0
    error_ticks: int = 0
    worst_excursion_rad: float = 0.0
    listener_errors: int = 0


HOLDING = "holding still after the e-stop was cleared, until a new command (target or pattern)"


@dataclass
class ControlTask:
    """One controller on one robot at `rate` Hz; see the module docstring."""

    robot: Robot
    controller: Controller
    safety: Safety
    clock: WallClock | LockstepClock
    rate: float
    T_control: int
    timeline: Timeline = field(default_factory=Timeline)
    pattern: Pattern = field(default_factory=Pattern)
    staleness: Staleness = field(default_factory=Staleness)
    listeners: list[Callable[[TickRecord, Observation | None], None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.counters = Counters()
        self.mode, self.reason = "starting", ""
        self.on_mode: Callable[[str, str], None] | None = None
        self.last: TickRecord | None = None
        self._plan = np.zeros(self.robot.motors)  # u_opt(i=1) of the previous period
        self._inputs_time = math.nan
        self._model_error = ""
        self._o, self._hit = 0.0, False  # o of the tick before and whether it was an onset, for the onsets
        self._joints_before: tuple[np.ndarray, float] | None = None  # angles and read time, for the brake
        self._range_error = ""  # why this tick's angles are outside the physical range, '' when inside
        self._range_joints: tuple[int, ...] = ()  # the joints outside it, and its wording for them
        self._range_reason = ""
        # After the e-stop's clear, until a new command: the e-stop's hold (zero torque, braked),
        # in mode run. ISO 13850: a reset must not start motion (the ready pose pulled the arm
        # back at 5.4 rad/s). Set and cleared by the daemon.
        self.holding = False

    def run(self, ticks: int | None = None, stop: threading.Event | None = None) -> None:
        """Tick until `ticks` have run or `stop` is set."""
        period = 1.0 / self.rate
        next_tick = self.clock.now()
        k = 0
        while (ticks is None or k < ticks) and not (stop is not None and stop.is_set()):
            self.clock.wait_until(next_tick)
            self.tick(k, self.clock.now(), next_tick + period)
            k += 1
            next_tick = self.clock.align(next_tick + period, period)
            late = self.clock.now() - next_tick
            if late > 1e-6 * period:  # overrun: count the periods missed, skip ahead, never burst
                skipped = math.floor(late / period) + 1
                self.counters.overruns += skipped
                next_tick += skipped * period

    def tick(self, k: int, t: float, deadline: float) -> TickRecord:
        """One read -> write -> update at tick time t."""
        try:
            obs, fault = self.robot.read(t), None
        except BusFault as exc:
            obs, fault = None, exc
        u = self._write(obs, fault)
        written = time.monotonic()
        sensor_to_command = written - self._inputs_time if self.mode == "run" else math.nan
        horizon = next_horizon(self.timeline, self.pattern, k, t, 1.0 / self.rate, self.T_control)
        started = time.perf_counter()
        result = self._update(obs, horizon, u)
        record = self._record(k, t, obs, u, horizon, result, started, deadline, sensor_to_command)
        self.last = record
        for listener in self.listeners:
            try:
                listener(record, obs)
            except Exception:  # a faulty consumer (a recorder, a plot) must never stop the arm's control
                self.counters.listener_errors += 1
                if self.counters.listener_errors == 1:
                    log.exception("a tick listener failed (counted from now on in listener_errors)")
        return record

    def _write(self, obs: Observation | None, fault: BusFault | None) -> np.ndarray:
        """Decide the mode (e-stop, bus fault, stale data, model fault, run) and write its command."""
        motors = self.robot.motors
        hold = self.safety.safe_command(motors)
        if fault is not None:
            if fault.torque_lost:  # someone turned torque off on purpose: a person must clear it
                try:
                    self.safety.estopped = True
                except OSError as exc:  # engaged in memory all the same; only the file failed
                    log.error("e-stop file %s: %s", self.safety.latch.path, exc)
            self._set_mode("error", f"servo bus: {fault}")
            self.counters.error_ticks += 1
            return hold
        self.counters.worst_excursion_rad = max(self.counters.worst_excursion_rad, self._excursion(obs))
        stale = self.staleness.judge(obs)
        self._range_error = self._range_fault(obs.angle)
        if self.safety.estopped:
            self._set_mode("estop", "e-stop engaged: torque off until cleared")
            u = hold
        elif self._range_error:  # not the arm's angles: every limit would push on a wrong reading
            self._set_mode(
                "error", f"joint angle out of its physical range, torque off: {self._range_error}{RANGE_HINT}"
            )
            self.counters.error_ticks += 1
            u = np.zeros(motors)
        elif stale:  # the servo data still brakes a fast arm, unless it is what went stale
            self._set_mode("safe", stale)
            self.counters.safe_ticks += 1
            u = hold if "servo" in stale else self._filter(hold, obs)
        elif self._model_error:
            self._set_mode("error", self._model_error)
            self.counters.error_ticks += 1
            u = self._filter(hold, obs)
        elif self.holding:
            self._set_mode("run", HOLDING)
            u = self._filter(hold, obs)
        else:
            self._set_mode("run")
            u = self._filter(self._plan, obs)
        try:
            self.robot.write(u)
        except BusFault as exc:
            self._set_mode("error", f"servo bus: {exc}")
            self.counters.error_ticks += 1
        return u

    def _range_fault(self, angle: np.ndarray) -> str:
        """Why the angles are outside the physical range ('' inside), worded once while the same joints stay out.

        A reason that changed with every reading would log a mode change every tick.
        """
        joints = self.safety.outside_range(angle)
        if joints != self._range_joints:
            self._range_joints, self._range_reason = joints, self.safety.describe_range(angle, joints)
        return self._range_reason

    def _update(self, obs: Observation | None, horizon: np.ndarray, u: np.ndarray) -> ControlStep | None:
        """Plan the next period; nothing outside run (or a model fault, which retries every tick)."""
        self._model_error = ""
        o = obs.o if obs is not None else 0.0
        self._hit, self._o = onsets([o], before=self._o, before_onset=self._hit).size > 0, o
        self.counters.hits += self._hit
        can_plan = obs is not None and (obs.mask is not None or not self.controller.needs_image)
        if self.mode in ("run", "error") and can_plan and not self.safety.estopped and not self._range_error:
            try:
                result = self.controller.step(obs, horizon, u)
            except NonFiniteError as exc:
                self._model_error = f"{self.controller.name}: {exc}"
            else:
                self._plan, self._inputs_time = result.u_send, obs.frame_time
                return result
        self.controller.reset()
        self._plan, self._inputs_time = np.zeros(self.robot.motors), math.nan
        return None

    def _record(self, k, t, obs, u, horizon, result, started, deadline, sensor_to_command) -> TickRecord:
        self.counters.ticks = k + 1
        now = self.clock.now()
        return TickRecord(
            tick=k,
            t=t,
            time=time.time() - (now - t),  # the tick's own time, not the end of its update: ticks compare across arms
            mode=self.mode,
            reason=self.reason,
            angle=obs.angle.tolist() if obs is not None else None,
            velocity=obs.velocity.tolist() if obs is not None else None,
            torque=obs.torque.tolist() if obs is not None else None,
            command=np.asarray(u, dtype=float).tolist(),
            measured=obs.o if obs is not None else 0.0,
            band_peak=obs.v if obs is not None else 0.0,
            hit=self._hit,
            target=horizon.tolist(),
            predicted=result.o_pred.tolist() if result is not None else None,
            loss=result.loss if result is not None else None,
            compute_ms=1e3 * (time.perf_counter() - started),
            slack_ms=1e3 * (deadline - now),
            sensor_to_command_ms=None if math.isnan(sensor_to_command) else 1e3 * sensor_to_command,
            overruns=self.counters.overruns,
            excursion_rad=self._excursion(obs) if obs is not None else math.nan,
            servos=self._servos(),
        )

    def _servos(self) -> dict | None:
        """The servos' health as last read, also when this tick's read failed (why a servo stopped)."""
        health = getattr(self.robot, "servo_health", None)
        return health() if health is not None else None

    def _filter(self, u: np.ndarray, obs: Observation) -> np.ndarray:
        """u through the safety layer at the observed joints, with the angles of one period before if read."""
        before, self._joints_before = self._joints_before, (obs.angle, obs.joints_time)
        one_period = before is not None and obs.joints_time - before[1] < 1.5 / self.rate  # not across a skip
        return self.safety.filter(u, obs.angle, obs.velocity, before[0] if one_period else None)

    def _excursion(self, obs: Observation) -> float:
        return excursion(obs.angle, self.safety.config)

    def _set_mode(self, mode: str, reason: str = "") -> None:
        if (mode, reason) != (self.mode, self.reason):
            self.mode, self.reason = mode, reason
            if self.on_mode is not None:
                self.on_mode(mode, reason)
