"""The robot as the control task sees it: an observation in, a torque command out.

Two implementations, one observation:
- `DriverRobot`: the three drivers and the state cache, on the hardware or on the twins in real
  time. Reading it blocks on the servo bus.
- `WorldRobot`: the MuJoCo world itself, in lockstep. It renders the camera view and takes the
  period's audio at each tick, and writing a command advances the world by one period.
Both feed the same perception code (silhouette and flow, band peak, task state), so an
observation means the same on either clock.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dtxd.drivers.base import DriverError, State
from dtxd.drivers.xm430 import TorqueDisabled, WatchdogExpired
from dtxd.perception.image import ImageConfig, ImagePipeline
from dtxd.perception.sound import band_peak
from dtxd.perception.task import SoundCalibration


class BusFault(Exception):
    """The servo bus gave no reading this tick; `torque_lost` when someone turned torque off under us."""

    def __init__(self, reason: str, torque_lost: bool = False) -> None:
        super().__init__(reason)
        self.torque_lost = torque_lost


@dataclass(frozen=True)
class Observation:
    """One tick's view of the robot: joints, silhouette and flow, band peak v, task state o, and their times."""

    t: float  # s, the tick on the task's clock
    angle: np.ndarray  # rad, per motor
    velocity: np.ndarray  # rad/s
    torque: np.ndarray  # N m
    joints_time: float  # s, when the servos were read
    mask: np.ndarray | None  # (64, 64) uint8 silhouette of the newest frame; None before the first
    flow: np.ndarray | None  # (2, 64, 64) float32 optical flow
    frame_time: float  # s, capture time of that frame (-inf: none)
    image: np.ndarray | None  # the newest raw RGB frame, the mask's (for recordings)
    v: float  # band peak of the audio window ending at t
    o: float  # task state from v (nan when no calibration)
    audio_age: float  # s since the audio window's end (inf: no audio)
    audio_missing: int  # samples missing from the window

    @property
    def frame_age(self) -> float:
        return self.t - self.frame_time

    @property
    def joints(self) -> np.ndarray:
        """DTXNET's joint input: angle, velocity, torque."""
        return np.concatenate([self.angle, self.velocity, self.torque])

    @property
    def dtxnet_image(self) -> np.ndarray | None:
        """DTXNET's image input: (mask, flow x, flow y), 3 x 64 x 64."""
        if self.mask is None:
            return None
        return np.concatenate([self.mask[None].astype(np.float32), self.flow])


class Robot(Protocol):
    """What the control task reads and commands."""

    motors: int
    has_camera: bool  # False: no frames ever come, and their age is not judged

    def read(self, t: float) -> Observation:
        """The observation at tick time t; BusFault when the servos gave nothing."""
        ...

    def write(self, u: np.ndarray) -> None:
        """Send the torque command (N m, per motor)."""
        ...


class _Perception:
    """Frame -> (mask, flow) once per new frame, audio window -> (v, o)."""

    def __init__(
        self, background: np.ndarray | None, image: ImageConfig, calibration: SoundCalibration | None, rate: float
    ):
        self.pipeline = ImagePipeline(background, image) if background is not None else None  # None: no camera
        self.calibration, self.sample_rate = calibration, rate
        self.mask: np.ndarray | None = None
        self.flow: np.ndarray | None = None

    def frame(self, image: np.ndarray) -> None:
        self.mask, self.flow = self.pipeline(image)

    def sound(self, samples: np.ndarray) -> tuple[float, float]:
        v = band_peak(samples, self.sample_rate)
        return v, float(self.calibration.task_state(v)) if self.calibration else math.nan

    def observe(self, t: float, joints, joints_time: float, frame_time: float, image, audio: tuple) -> Observation:
        """The observation at t: `joints` has angle, velocity and torque; `audio` is (samples or None, age, missing)."""
        samples, audio_age, audio_missing = audio
        v, o = self.sound(samples) if samples is not None else (0.0, 0.0)
        return Observation(
            t=t,
            angle=joints.angle,
            velocity=joints.velocity,
            torque=joints.torque,
            joints_time=joints_time,
            mask=self.mask,
            flow=self.flow,
            frame_time=frame_time,
            image=image,
            v=v,
            o=o,
            audio_age=audio_age,
            audio_missing=audio_missing,
        )


class DriverRobot:
    """The drivers and the state cache (dtxd.devices.Devices), read at the tick: hardware or twins in real time."""

    def __init__(self, devices, image: ImageConfig, calibration: SoundCalibration | None, window: int) -> None:
        self.devices, self.window = devices, window
        self.motors = len(devices.bus.config.ids)
        self.has_camera = devices.camera is not None
        self._perception = _Perception(devices.background, image, calibration, devices.mic.config.sample_rate)
        self._frame_seq = -1
        self.watchdog_expiries = 0

    def read(self, t: float) -> Observation:
        bus = self.devices.bus
        reading, joints_time = self._read_bus(bus)
        snap = self.devices.cache.snapshot(t, self.window)
        image = snap.frame.value.image if snap.frame is not None else None
        if snap.frame is not None and snap.frame.seq != self._frame_seq:
            self._perception.frame(image)
            self._frame_seq = snap.frame.seq
        a = snap.audio
        audio = (a.samples, a.age, a.missing) if a is not None else (None, math.inf, self.window)
        return self._perception.observe(t, reading, joints_time, snap.frame_time, image, audio)

    def servo_health(self) -> dict:
        """Temperature, input voltage and hardware errors of the servos, as the bus last read them."""
        return self.devices.bus.health.as_dict()

    def _read_bus(self, bus):
        lock = self.devices.bus_lock  # the supervisor restarts a failed bus under it: never wait for that
        if not lock.acquire(blocking=False):
            raise BusFault(f"servo bus restarting: {bus.error or 'after an error'}")
        with contextlib.ExitStack() as held:
            held.callback(lock.release)
            if bus.state is not State.ACTIVE:
                raise BusFault(f"servo bus {bus.state.value}: {bus.error or 'restarting'}")
            try:
                try:
                    return bus.read(), time.monotonic()
                except WatchdogExpired:  # a stalled loop let the servos stop themselves: re-arm at once
                    self.watchdog_expiries += 1
                    bus.rearm()
                    return bus.read(), time.monotonic()
            except Exception as exc:  # a DriverError, or whatever else the bus raised: no reading this tick
                raise self._fault(bus, exc) from exc

    def write(self, u: np.ndarray) -> None:
        bus = self.devices.bus
        try:
            bus.write(u)
        except Exception as exc:
            raise self._fault(bus, exc) from exc

    @staticmethod
    def _fault(bus, exc: Exception) -> BusFault:
        """The bus in ERROR (the supervisor restarts it) and the fault the task sees; nothing else escapes."""
        reason = str(exc) if isinstance(exc, DriverError) else f"{type(exc).__name__}: {exc}"
        if bus.state is not State.ERROR:
            bus.fail(reason)
        return BusFault(reason, torque_lost=isinstance(exc, TorqueDisabled))


class WorldRobot:
    """The MuJoCo world in lockstep: a command written at one tick is applied until the next is read.

    `read(t)` first advances the world to t with the pending command, so that the controller's
    update sees the world at t with u_opt(i=0) still to be applied, as in real time. With
    `render` off the camera is skipped (no image, mask or flow): most of a tick's cost for a
    controller that plans on joints alone. The audio window ends `audio_delay` s before t
    (`[sound] lockstep_delay`), as late as the real-time path hears the drum.
    """

    def __init__(
        self,
        world,
        image: ImageConfig,
        calibration: SoundCalibration | None,
        window: int,
        render: bool = True,
        audio_delay: float = 0.0,
    ) -> None:
        self.world, self.window, self.render = world, window, render
        self.motors = 2
        self.has_camera = True  # the world renders whenever `render` is on
        self.period = 1.0 / world.params.control_rate
        self.background = world.render_background()
        self._perception = _Perception(self.background, image, calibration, world.params.sound.sample_rate)
        self.delay = round(audio_delay * world.params.sound.sample_rate)  # samples
        self.audio = np.zeros(window + self.delay, np.float32)  # the heard window, then the delay's samples
        self.pending = np.zeros(self.motors)

    def read(self, t: float) -> Observation:
        while self.world.time < t - 0.5 * self.period:
            self.world.step(self.pending)
            self.audio = np.concatenate([self.audio, self.world.pull_audio()])[-len(self.audio) :]
        js = self.world.joint_state()
        image = self.world.render() if self.render else None
        if image is not None:
            self._perception.frame(image)
        return self._perception.observe(t, js, t, t, image, (self.audio[: self.window], 0.0, 0))

    def write(self, u: np.ndarray) -> None:
        self.pending = np.asarray(u, dtype=float)
