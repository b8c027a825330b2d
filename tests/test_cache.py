"""The state cache maps the camera's clock onto the host clock and picks frames by capture time."""

from __future__ import annotations

import numpy as np

from dtxd.control.cache import ClockMap, StateCache
from dtxd.drivers.base import Sample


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
    settled = slice(15, None)  # after a window of frames
    error = np.abs(mapped[settled] - truth[settled])  # the smallest delay of the last window (>= 1 ms)
    assert np.median(error) < 0.003 and error.max() < 0.010
    assert (host - truth).mean() > 0.009  # the arrival time alone would be 10 ms late on average


def test_a_device_clock_that_jumps_is_followed_within_the_window() -> None:
    clock = ClockMap()
    device, host = _arrivals(4.0, offset=100.0)
    for h, d in zip(host, device, strict=True):
        clock.update(h, d)
    # The device clock restarts from 0 (a reset camera, a paused twin): offset grows by 4 s.
    device2, host2 = _arrivals(4.0, offset=104.0, seed=1)
    mapped = np.array([clock.update(h, d) for h, d in zip(host2, device2, strict=True)])
    assert np.all(mapped <= host2)
    late = host2 - host2[0] > clock.window + 0.1
    error = np.abs(mapped[late] - (device2[late] + 104.0))
    assert np.median(error) < 0.003 and error.max() < 0.010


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


def test_a_device_clock_that_runs_slow_is_followed() -> None:
    # The twin's world clock under load: 8 % slower than the host's.
    clock = ClockMap()
    host_capture = np.arange(0.0, 10.0, 1 / 30)
    device = 0.92 * host_capture + 7.0
    delay = np.random.default_rng(2).uniform(0.001, 0.020, host_capture.size)
    mapped = np.array([clock.update(h + d, x) for h, d, x in zip(host_capture, delay, device, strict=True)])
    settled = host_capture > 1.0
    error = mapped[settled] - host_capture[settled]
    assert np.all(error < 0.02) and np.all(error > -0.08 * clock.window - 0.005)
