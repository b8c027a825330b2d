"""The state cache: the newest camera frames and the audio, keyed by host monotonic time.

The camera driver calls `on_frame` from its own thread; the control side asks for a
`Snapshot` at a tick time t: the newest frame captured at or before t, with its age, and the
audio window that ends at t (from the microphone driver's ring buffer, which maps its sample
clock onto the host clock itself). A frame's capture time is its device timestamp mapped onto
the host clock by a `ClockMap` (drivers/clock.py, as the microphone's sample clock is), so its
age counts the transport delay too. Joint readings need no cache: the control task reads the
bus itself, at the tick (read -> update -> write).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from dtxd.drivers.base import Sample
from dtxd.drivers.clock import ClockMap
from dtxd.drivers.mic import AudioWindow


@dataclass(frozen=True)
class Snapshot:
    """What the sensors said at time t."""

    t: float
    frame: Sample | None
    audio: AudioWindow | None
    frame_time: float = float("-inf")  # host clock time at which `frame` was captured

    @property
    def frame_age(self) -> float:
        """Seconds since the frame was captured (inf for none)."""
        return self.t - self.frame_time


class StateCache:
    """A ring buffer of camera frames keyed by capture time on the host clock, and the audio window."""

    def __init__(self, audio_window: Callable[[float, int], AudioWindow] | None = None, depth: int = 32) -> None:
        self._lock = threading.Lock()
        self._frames: deque[tuple[float, Sample]] = deque(maxlen=depth)
        self._clock = ClockMap()
        self._audio_window = audio_window

    def on_frame(self, sample: Sample) -> None:
        with self._lock:
            self._frames.append((self._clock.update(sample.host_time, sample.device_time), sample))

    def snapshot(self, t: float, audio_samples: int = 0) -> Snapshot:
        """The newest frame captured at or before t, and `audio_samples` ending at t."""
        with self._lock:
            # Arrived by t (its capture time is earlier still).
            newest = next(((c, f) for c, f in reversed(self._frames) if f.host_time <= t), None)
        audio = self._audio_window(t, audio_samples) if self._audio_window and audio_samples else None
        if newest is None:
            return Snapshot(t, None, audio)
        return Snapshot(t, newest[1], audio, newest[0])
