"""The whole twin: the world with the servo bus, the camera and the microphone twins on it.

`TwinRig` owns a `World` and the three device twins. The drivers connect to the twins exactly
as to the hardware: the servo bus on `rig.bus.port`, the camera as `rig.camera.device`, the
microphone as the ALSA device `rig.mic.device_name`. `run_realtime` advances the world at
wall-clock pace in a thread of its own: physics and servo loop at 150 Hz, a camera frame at
the camera's rate, and the audio as it is produced.
"""

from __future__ import annotations

import logging
import threading
import time

from sim.dxl_twin import BusPhysics, DxlBusTwin
from sim.mic_twin import MicTwin
from sim.params import WorldParams
from sim.rs_twin import RealSenseTwin
from sim.world import World

log = logging.getLogger(__name__)


class TwinRig:
    """World + servo bus + camera + microphone, advanced together."""

    def __init__(
        self,
        params: WorldParams | None = None,
        seed: int = 0,
        ids: tuple[int, ...] = (1, 2),
        camera_fps: int = 30,
    ) -> None:
        self.world = World(params, seed=seed)
        self.bus = DxlBusTwin(ids, stall_torque=self.world.params.servo.stall_torque)
        self.physics = BusPhysics(self.world, self.bus)
        self.camera = RealSenseTwin(self.world.params.camera, fps=camera_fps)
        self.camera_fps = camera_fps
        self.mic = MicTwin(self.world.params.sound.sample_rate)
        self.background = self.world.render_background()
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
        deadline = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                self.physics.advance(chunk)
                self.mic.write(self.world.pull_audio())
                k += 1
                if k % per_frame == 0:
                    self.camera.push(self.world.render(), self.world.time)
                deadline += dt
                lag = time.monotonic() - deadline
                if lag > per_frame * dt:  # stalled by more than a frame: skip ahead, do not burst
                    self.overruns += 1
                    deadline = time.monotonic()
                elif lag < 0:
                    self._stop.wait(-lag)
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
