"""The state cache maps the camera's clock onto the host clock and picks frames by capture time."""

from __future__ import annotations

import numpy as np

from drivers.base import Sample
from dtxd.cache import ClockMap, StateCache


def _arrivals(seconds: float, offset: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Device times of 30 fps frames and their host arrivals after 1-20 ms of transport."""
    device = np.arange(0.0, seconds, 1 / 30)
    delay = np.random.default_rng(seed).uniform(0.001, 0.020, device.size)
    return device, device + offset + delay


def test_the_map_recovers_capture_times_to_within_the_smallest_delay() -> None:
    clock = ClockMap()
    device, host = _arrivals(10.0, offset=1234.5)
    mapped = np.array([clock.update(h, d) for h, d in zip(host, device, strict=True)])
    truth = device + 1234.5
    assert np.all(mapped <= host)  # never captured after it arrived
    settled = slice(60, None)  # after 2 s of frames
    assert np.abs(mapped[settled] - truth[settled]).max() < 0.003  # 1 ms of it is the smallest delay possible
    assert (host - truth).mean() > 0.009  # the arrival time alone would be 10 ms late on average


def test_a_device_clock_that_jumps_is_followed_within_the_window() -> None:
    clock = ClockMap(window=2.0)
    device, host = _arrivals(4.0, offset=100.0)
    for h, d in zip(host, device, strict=True):
        clock.update(h, d)
    # The device clock restarts from 0 (a reset camera, a paused twin): offset grows by 4 s.
    device2, host2 = _arrivals(4.0, offset=104.0, seed=1)
    mapped = np.array([clock.update(h, d) for h, d in zip(host2, device2, strict=True)])
    assert np.all(mapped <= host2)
    late = host2 - host2[0] > 2.1
    assert np.abs(mapped[late] - (device2[late] + 104.0)).max() < 0.003  # 1 ms of it is the smallest delay possible


def test_a_frame_delivered_late_is_as_old_as_its_capture() -> None:
    cache = StateCache()
    device, host = _arrivals(3.0, offset=50.0)
    for k, (h, d) in enumerate(zip(host, device, strict=True)):
        cache.on_frame(Sample(h, d, k, f"frame {k}"))
    last = host[-1]
    # A frame captured 30 ms after the last one, but delivered 250 ms after its capture.
    cache.on_frame(Sample(last + 0.25, device[-1] + 0.03, 999, "late frame"))
    early = cache.snapshot(last + 0.01)
    assert early.frame.value == f"frame {len(device) - 1}"  # the late one had not arrived yet
    snap = cache.snapshot(last + 0.26)
    assert snap.frame.value == "late frame"
    assert 0.24 < snap.frame_age < 0.26  # judged by capture time, not by arrival
    assert StateCache().snapshot(1.0).frame_age == float("inf")
