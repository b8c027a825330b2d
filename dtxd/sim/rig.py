"""The whole twin: the world with the servo bus, the camera and the microphone twins on it.

`TwinRig` owns a `World` and the three device twins. The drivers connect to the twins exactly
as to the hardware: the servo bus on `rig.bus.port`, the camera as `rig.camera.device`, the
microphone as the ALSA device `rig.mic.device_name`. `run_realtime` advances the world at
wall-clock pace in a thread of its own: physics and servo loop at 150 Hz, a camera frame at
the camera's rate, and the audio as it is produced. `BusPhysics` couples the servo bus to the
world, and `run_paced` is the one real-time loop (`python -m dtxd.sim.dxl_twin` runs it too).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.mic_twin import MicTwin
from dtxd.sim.params import WorldParams
from dtxd.sim.world import MOTORS, World

log = logging.getLogger(__name__)


class BusPhysics:
    """Couples the bus to the world: servo torques in, motor-side joint state out."""

    CHUNK = 4  # physics substeps per servo-loop update: 150 Hz for the position PID

    def __init__(self, world: World, bus: DxlBusTwin) -> None:
        if len(bus.servos) < len(MOTORS):
            raise ValueError(f"the world has {len(MOTORS)} motors, the bus only {len(bus.servos)} servos")
        self.world = world
        self.bus = bus
        self.sense()

    def sense(self) -> None:
        """Copy the world's motor-side state into the first servos' present values."""
        js = self.world.joint_state()
        self.bus.sense(js.angle, js.velocity, js.torque)

    def advance(self, substeps: int) -> None:
        """Step the world `substeps` physics steps, refreshing servo torques every CHUNK."""
        dt = self.world.params.timestep
        done = 0
        while done < substeps:
            n = min(self.CHUNK, substeps - done)
            torque = self.bus.torques(self.world.joint_state().velocity, n * dt)
            self.world.step(torque, substeps=n)
            self.sense()
            done += n


def run_paced(
    step: Callable[[], None],
    period: float,
    stop: threading.Event,
    max_lag: float,
    on_skip: Callable[[], None] = lambda: None,
) -> None:
    """Call `step` once every `period` s of wall-clock time until `stop` is set.

    When a step ends more than `max_lag` s behind the clock (the machine stalled), the schedule
    restarts from now, and `on_skip` is called, rather than catching up in a burst of steps.
    """
    deadline = time.monotonic()
    while not stop.is_set():
        step()
        deadline += period
        lag = time.monotonic() - deadline
        if lag > max_lag:
            on_skip()
            deadline = time.monotonic()
        elif lag < 0:
            stop.wait(-lag)


class FrameSink(Protocol):
    """Whatever takes the rendered camera frames: the software D435 twin, or a socket to another process."""

    def push(self, image: np.ndarray, timestamp_s: float) -> int: ...


def _camera_twin(world: World, fps: int):
    """The D435 twin, imported here: a rig without a camera runs where pyrealsense2 is not installed."""
    from dtxd.sim.rs_twin import RealSenseTwin

    return RealSenseTwin(world.params.camera, fps=fps)


class TwinRig:
    """World + servo bus + camera (unless `camera` is off) + microphone, advanced together."""

    def __init__(
        self,
        params: WorldParams | None = None,
        seed: int = 0,
        ids: tuple[int, ...] = (1, 2),
        camera_fps: int = 30,
        camera: bool = True,
        frames: FrameSink | None = None,
    ) -> None:
        self.world = World(params, seed=seed)
        self.bus = DxlBusTwin(ids, stall_torque=self.world.params.servo.stall_torque)
        self.physics = BusPhysics(self.world, self.bus)
        # Where rendered frames go: the in-process software D435, or `frames` (another process's
        # camera, `sim.robot`); None: no frames are rendered.
        self.camera = _camera_twin(self.world, camera_fps) if camera else frames
        self.camera_fps = camera_fps
        self.mic = MicTwin(self.world.params.sound.sample_rate)
        self.background = self.world.render_background() if camera else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.overruns = 0  # physics chunks that fell more than a frame behind the wall clock
        self.error: BaseException | None = None

    def start(self) -> TwinRig:
        """Serve the bus and the microphone device; call before opening the drivers."""
        self.bus.start()
        self.mic.start()
        return self

    def run_realtime(self) -> None:
        """Advance the world at wall-clock pace in a background thread until close()."""
        self._thread = threading.Thread(target=self._realtime, name="twin-rig", daemon=True)
        self._thread.start()

    def _realtime(self) -> None:
        chunk = BusPhysics.CHUNK
        dt = chunk * self.world.params.timestep
        per_frame = max(1, round(1.0 / (self.camera_fps * dt)))
        k = 0

        def step() -> None:
            nonlocal k
            self.physics.advance(chunk)
            self.mic.write(self.world.pull_audio())
            k += 1
            if self.camera is not None and k % per_frame == 0:
                self.camera.push(self.world.render(), self.world.time)

        def skipped() -> None:
            self.overruns += 1

        try:
            run_paced(step, dt, self._stop, max_lag=per_frame * dt, on_skip=skipped)
        except BaseException as exc:  # reported through .error; the drivers then go stale
            log.exception("twin rig stopped")
            self.error = exc

    def close(self) -> None:
        """Stop the world thread and the twins; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.mic.close()
        self.bus.close()
        self.world.close()

    def __enter__(self) -> TwinRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
