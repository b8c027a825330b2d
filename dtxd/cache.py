"""The state cache: the newest camera frames and the audio, keyed by host monotonic time.

The camera driver calls `on_frame` from its own thread; the control side asks for a
`Snapshot` at a tick time t: the newest frame at or before t, with its age, and the audio
window that ends at t (from the microphone driver's ring buffer). Joint readings need no
cache: the control task reads the bus itself, at the tick (read -> update -> write).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from drivers.base import Sample
from drivers.mic import AudioWindow


@dataclass(frozen=True)
class Snapshot:
    """What the sensors said at time t."""

    t: float
    frame: Sample | None
    audio: AudioWindow | None

    def age(self, sample: Sample | None) -> float:
        """Seconds since the sample's host time (inf for none)."""
        return float("inf") if sample is None else self.t - sample.host_time


class StateCache:
    """A ring buffer of camera frames, and the audio window function."""

    def __init__(self, audio_window: Callable[[float, int], AudioWindow] | None = None, depth: int = 32) -> None:
        self._lock = threading.Lock()
        self._frames: deque[Sample] = deque(maxlen=depth)
        self._audio_window = audio_window

    def on_frame(self, sample: Sample) -> None:
        with self._lock:
            self._frames.append(sample)

    @staticmethod
    def _newest(buffer: deque[Sample], t: float) -> Sample | None:
        for sample in reversed(buffer):
            if sample.host_time <= t:
                return sample
        return None

    def snapshot(self, t: float, audio_samples: int = 0) -> Snapshot:
        """The newest frame at or before t, and `audio_samples` ending at t."""
        with self._lock:
            frame = self._newest(self._frames, t)
        audio = self._audio_window(t, audio_samples) if self._audio_window and audio_samples else None
        return Snapshot(t, frame, audio)
