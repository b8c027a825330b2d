"""Clock mapping: a device clock onto the host monotonic clock, from the arrival times of samples.

Every sample reaches the host after the device took it, so `host arrival - device time` is the
clock offset plus a transport delay that is never negative and only sometimes large (scheduling,
a busy machine). The smallest such value is the estimate of the offset: it is late by the
smallest delay seen. A `ClockMap` keeps it and decides how it may rise again, which is what tells
its two users apart:

- the camera (the defaults): the estimate is the minimum over the last `window` seconds, so it
  follows within the window any change: a clock that jumps (a reset camera), or one that runs
  at another rate. A real camera's clock differs by parts per million, but the twin's world
  clock falls behind whenever the machine cannot keep real time, and then the estimate lags by
  at most that rate difference times `window` (40 ms for a world 8 % slow);
- the microphone: the sample clock runs at the ADC's rate, so a rise is either drift, followed
  no faster than `max_drift`, or samples lost upstream: a rise beyond `tolerance` that holds for
  `confirm` is a step, and the device times after the step map through a new segment, so that
  samples from before it keep their own offset.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

_STEP_ARRIVALS = 3  # a rise seen in fewer arrivals is a burst of late ones, however long it took


@dataclass
class _Rise:
    """Arrivals later than the estimate by more than the tolerance, since `host_time`."""

    host_time: float
    offset: float  # the smallest offset among them
    arrivals: int


class ClockMap:
    """Maps a device clock onto the host monotonic clock: host = device + offset, per segment."""

    def __init__(
        self,
        window: float = 0.5,
        max_drift: float = math.inf,
        tolerance: float = math.inf,
        confirm: float = 0.0,
    ) -> None:
        """A map with no arrivals yet.

        `window` (s): span of the running minimum the estimate rises to. `max_drift` (s/s): the
        fastest it rises. `tolerance` (s): a rise beyond it is not drift; held for `confirm` s,
        it is a step that starts a new segment.
        """
        self.window = window
        self.max_drift = max_drift
        self.tolerance = tolerance
        self.confirm = confirm
        self.last_step = 0.0  # s, the rise of the offset the last update confirmed as a step; 0 if none
        self._offsets: list[float] = []  # per segment, oldest first
        self._ends: list[float] = []  # device time of the last arrival of each segment but the newest
        self._last = -math.inf  # device time of the newest arrival that fitted the newest segment
        self._resync = True
        self._rise: _Rise | None = None
        self._seen: deque[tuple[float, float]] = deque()  # (host arrival, offset), offsets increasing
        self._previous = -math.inf  # host time of the previous arrival

    @property
    def ready(self) -> bool:
        """Whether any arrival has been accounted for."""
        return bool(self._offsets)

    def resync(self) -> None:
        """The device clock restarts: the next arrival begins a new segment, no step implied."""
        self._resync = True

    def update(self, host_time: float, device_time: float) -> float:
        """Account for a sample taken at `device_time` that arrived at `host_time`; returns its host time."""
        offset = host_time - device_time
        self.last_step = 0.0
        if self._resync:
            self._resync = False
            self._new_segment(offset)
        elif offset > self._offsets[-1] + self.tolerance:
            self._rising(host_time, offset)
        else:
            self._rise = None
            self._offsets[-1] = min(self._offsets[-1], offset)
        if self._rise is None:
            self._last = device_time
        self._follow(host_time, offset)
        self._previous = host_time
        return device_time + self._offsets[-1]

    def to_host(self, device_time: float) -> float:
        """Estimated host time of `device_time`, through the segment it belongs to."""
        k = bisect.bisect_left(self._ends, device_time)
        return device_time + self._offsets[k]

    def to_device(self, host_time: float) -> float:
        """Device time at `host_time`; one inside a step maps to the last device time before it."""
        for k in range(len(self._offsets) - 1, -1, -1):
            device_time = host_time - self._offsets[k]
            if k == 0 or device_time > self._ends[k - 1]:
                return device_time if k == len(self._ends) else min(device_time, self._ends[k])
        raise ValueError("no arrivals yet")

    def forget_before(self, device_time: float) -> None:
        """Drop the segments that end before `device_time`."""
        while self._ends and self._ends[0] < device_time:
            del self._ends[0], self._offsets[0]

    def _new_segment(self, offset: float) -> None:
        """Close the newest segment at the last arrival that fitted it and start one at `offset`."""
        if self._offsets:
            self._ends.append(self._last)
        self._offsets.append(offset)
        self._rise = None
        self._seen.clear()

    def _rising(self, host_time: float, offset: float) -> None:
        """An arrival later than the estimate by more than the tolerance: a step, once it holds."""
        rise = self._rise
        if rise is None:
            self._rise = _Rise(host_time, offset, 1)
            return
        rise.offset = min(rise.offset, offset)
        rise.arrivals += 1
        if host_time - rise.host_time >= self.confirm and rise.arrivals >= _STEP_ARRIVALS:
            step = rise.offset - self._offsets[-1]
            self._new_segment(rise.offset)
            self.last_step = step

    def _follow(self, host_time: float, offset: float) -> None:
        """Raise the estimate towards the minimum of the window, by no more than drift allows."""
        seen = self._seen
        while seen and seen[-1][1] >= offset:
            seen.pop()  # a monotonic deque: older, larger offsets can never be the minimum again
        seen.append((host_time, offset))
        while host_time - seen[0][0] > self.window:
            seen.popleft()
        # A minimum above the estimate by less than a step is drift (or a host too busy to ever
        # answer promptly): follow it, no faster than a clock can drift.
        rise = seen[0][1] - self._offsets[-1]
        if 0 < rise <= self.tolerance:
            if math.isfinite(self.max_drift):
                rise = min(rise, self.max_drift * (host_time - self._previous))
            self._offsets[-1] += rise
