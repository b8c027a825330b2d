"""The D435 driver against its twin: frames go through librealsense as from the camera."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pyrealsense2 as rs
import pytest

from dtxd.drivers.base import DeviceNotFound, DriverError, LifecycleError, Sample, State
from dtxd.drivers.d435 import ColorFrame, D435Config, D435Driver
from dtxd.sim.rs_twin import TWIN_SERIAL, RealSenseTwin
from tests.support.loopback import wait_for

WAIT = 2.0  # s, longest wait for frames to reach a listener


class Collector:
    """A listener that keeps every sample and lets the test wait for a count."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self._cond = threading.Condition()

    def __call__(self, sample: Sample) -> None:
        with self._cond:
            self.samples.append(sample)
            self._cond.notify_all()

    def wait_for(self, n: int) -> list[Sample]:
        """The first n samples; fails if they do not come within WAIT."""
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.samples) >= n, WAIT), (
                f"{len(self.samples)} of {n} frames arrived"
            )
            return self.samples[:n]


@pytest.fixture
def twin() -> RealSenseTwin:
    return RealSenseTwin()


def started(twin: RealSenseTwin, config: D435Config | None = None) -> tuple[D435Driver, Collector]:
    """A driver on the twin, configured and active, with a collecting listener.

    The default queue holds 32 frames, so that on a busy machine no test but the overflow test
    loses a frame to a delivery thread that is scheduled late.
    """
    driver = D435Driver(config or D435Config(queue_size=32), device=twin.device)
    collector = Collector()
    driver.add_listener(collector)
    driver.configure()
    driver.activate()
    return driver, collector


def blank(value: int = 0) -> np.ndarray:
    """A uniform 480x640 RGB frame."""
    return np.full((480, 640, 3), value, np.uint8)


def test_rendered_frames_arrive_intact(world, twin: RealSenseTwin) -> None:
    driver, got = started(twin)
    try:
        assert driver.state is State.ACTIVE and driver.serial == TWIN_SERIAL
        sent, times, pushed_at = [], [], []
        for _ in range(8):
            world.step((0.3, -0.2))
            image = world.render()
            pushed_at.append(time.monotonic())
            twin.push(image, world.time)
            sent.append(image.copy())
            times.append(world.time)
            image[:] = 0  # the caller's buffer may change once push returns
        samples = got.wait_for(8)
    finally:
        driver.close()
    assert not np.array_equal(sent[0], sent[-1]), "the arm should move between frames"
    for i, s in enumerate(samples):
        assert isinstance(s.value, ColorFrame)
        assert s.seq == i and s.value.frame_number == i
        assert np.array_equal(s.value.image, sent[i])
        assert s.value.image.shape == (480, 640, 3) and s.value.image.dtype == np.uint8
        assert not s.value.image.flags.writeable
        assert s.device_time == pytest.approx(times[i], abs=1e-9)
        assert s.value.domain == "hardware_clock"
        assert s.host_time >= pushed_at[i]
    host = [s.host_time for s in samples]
    assert host == sorted(host)
    stats = driver.stats
    assert (stats.received, stats.delivered, stats.dropped) == (8, 8, 0)


def test_twin_advertises_the_d435_colour_stream(twin: RealSenseTwin) -> None:
    driver = D435Driver(D435Config(serial=TWIN_SERIAL), device=twin.device)
    try:
        driver.configure()
        intr, fps = driver.profile.get_intrinsics(), driver.profile.fps()
    finally:
        driver.close()
    assert (intr.width, intr.height, fps) == (640, 480, 30)
    assert intr.fy == pytest.approx(240 / math.tan(math.radians(21.0)), rel=1e-6)
    assert (intr.ppx, intr.ppy) == (320.0, 240.0)
    assert twin.device.get_info(rs.camera_info.name) == "Intel RealSense D435 (dtxd twin)"


def test_frame_number_gaps_count_as_drops(twin: RealSenseTwin) -> None:
    driver, got = started(twin)
    try:
        for k, n in enumerate((0, 1, 2, 5, 6, 10)):
            twin.push(blank(n), n / 30.0, frame_number=n)
            got.wait_for(k + 1)  # one at a time: a busy machine must not overflow the queue
        samples = got.wait_for(6)
    finally:
        driver.close()
    assert [s.value.frame_number for s in samples] == [0, 1, 2, 5, 6, 10]
    stats = driver.stats
    assert (stats.dropped_gaps, stats.dropped_queue, stats.dropped) == (5, 0, 5)


def test_a_slow_listener_overflows_the_queue_and_it_is_counted(twin: RealSenseTwin) -> None:
    entered, release = threading.Event(), threading.Event()

    def slow(sample: Sample) -> None:
        entered.set()
        release.wait(WAIT)

    driver = D435Driver(D435Config(queue_size=2), device=twin.device)
    driver.add_listener(slow)
    got = Collector()
    driver.add_listener(got)
    driver.configure()
    driver.activate()
    try:
        twin.push(blank(), 0.0)
        assert entered.wait(WAIT)  # frame 0 is now with the listener, the queue is empty
        for n in range(1, 10):
            twin.push(blank(n), n / 30.0)
        assert wait_for(lambda: driver.stats.received >= 10, WAIT)
        release.set()
        samples = got.wait_for(3)
        time.sleep(0.05)  # a quiet time in which nothing more may come: a duration, not a wait
    finally:
        driver.close()
    assert [s.value.frame_number for s in got.samples] == [0, 8, 9]
    assert [s.seq for s in samples] == [0, 1, 2]
    stats = driver.stats
    assert (stats.received, stats.delivered, stats.dropped_queue, stats.dropped_gaps) == (10, 3, 7, 0)


def test_a_failing_listener_does_not_stop_the_stream(twin: RealSenseTwin) -> None:
    def broken(sample: Sample) -> None:
        raise RuntimeError("listener bug")

    driver = D435Driver(device=twin.device)
    got = Collector()
    driver.add_listener(got)
    driver.add_listener(broken)
    driver.configure()
    driver.activate()
    try:
        twin.push(blank(), 0.0)
        twin.push(blank(), 1 / 30)
        samples = got.wait_for(2)  # the second frame comes after the listener raised on the first
    finally:
        driver.close()
    assert [s.value.frame_number for s in samples] == [0, 1]


def test_restart_resets_the_frame_counter_without_counting_drops(twin: RealSenseTwin) -> None:
    driver, got = started(twin)
    try:
        twin.push(blank(), 0.0, frame_number=40)
        twin.push(blank(), 0.1, frame_number=41)
        got.wait_for(2)
        driver.deactivate()
        twin.push(blank(), 0.2, frame_number=42)  # nobody streams: librealsense drops it
        driver.activate()
        twin.push(blank(), 0.3, frame_number=0)
        twin.push(blank(), 0.4, frame_number=1)
        samples = got.wait_for(4)
    finally:
        driver.close()
    assert [s.value.frame_number for s in samples] == [40, 41, 0, 1]
    assert driver.stats.dropped == 0 and driver.stats.received == 4


def test_a_wrong_serial_is_named_with_the_serials_found(twin: RealSenseTwin) -> None:
    driver = D435Driver(D435Config(serial="123456789012"), device=twin.device)
    with pytest.raises(DeviceNotFound, match=r"serial 123456789012.*found: twin-d435"):
        driver.configure()
    assert driver.state is State.ERROR and "123456789012" in driver.error
    driver.close()


def test_no_camera_attached_is_a_clear_error() -> None:
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is attached to this machine")
    with pytest.raises(DeviceNotFound, match="no RealSense camera: none is attached"):
        D435Driver(D435Config()).configure()
    with pytest.raises(DeviceNotFound, match="serial 123456789012: none is attached"):
        D435Driver(D435Config(serial="123456789012")).configure()


def test_an_unsupported_stream_names_what_was_asked_and_what_is_offered(twin: RealSenseTwin) -> None:
    driver = D435Driver(D435Config(fps=60), device=twin.device)
    with pytest.raises(DriverError, match=r"twin-d435.*no 640x480 rgb8 @ 60 fps.*offers: 640x480 rgb8 @ 30 fps"):
        driver.configure()
    driver.close()


def test_a_sensor_in_use_is_refused_with_the_serial(twin: RealSenseTwin) -> None:
    first = D435Driver(device=twin.device)
    second = D435Driver(device=twin.device)
    try:
        first.configure()
        with pytest.raises(DriverError, match=r"twin-d435.*cannot open"):
            second.configure()
    finally:
        second.close()
        first.close()


def test_close_is_safe_from_every_state(twin: RealSenseTwin) -> None:
    fresh = D435Driver(device=twin.device)
    fresh.close()
    fresh.close()
    assert fresh.state is State.FINALIZED
    failed = D435Driver(D435Config(serial="nope"), device=twin.device)
    with pytest.raises(DeviceNotFound):
        failed.configure()
    failed.close()
    assert failed.state is State.FINALIZED
    for steps in (("configure",), ("configure", "activate"), ("configure", "activate", "deactivate")):
        driver = D435Driver(device=twin.device)
        for step in steps:
            getattr(driver, step)()
        driver.close()
        driver.close()
        assert driver.state is State.FINALIZED, steps


def test_activating_twice_is_a_lifecycle_error(twin: RealSenseTwin) -> None:
    driver, _ = started(twin)
    try:
        with pytest.raises(LifecycleError, match="active"):
            driver.activate()
        assert driver.state is State.ACTIVE
    finally:
        driver.close()


def test_after_close_the_sensor_is_stopped_and_released(twin: RealSenseTwin) -> None:
    driver, got = started(twin)
    twin.push(blank(), 0.0)
    got.wait_for(1)
    driver.close()
    twin.push(blank(), 1 / 30)
    time.sleep(0.05)  # a quiet time in which nothing may come: a duration, not a wait
    assert len(got.samples) == 1 and driver.stats.received == 1
    # Opening succeeds only on a closed sensor, and librealsense closes only a stopped one.
    twin.sensor.open(twin.profile)
    twin.sensor.close()


def test_pyrealsense2_copies_the_pixels_of_a_software_frame(twin: RealSenseTwin) -> None:
    """The twin's memory safety rests on this binding behaviour; a new pyrealsense2 must keep it."""
    queue = rs.frame_queue(4)
    twin.sensor.open(twin.profile)
    twin.sensor.start(queue)
    try:
        pixels = blank(7)
        frame = rs.software_video_frame()
        frame.pixels = pixels
        pixels[:] = 99  # after the binding took the buffer, before librealsense sees it
        frame.bpp, frame.stride, frame.timestamp, frame.frame_number = 3, 640 * 3, 5.0, 3
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.profile = twin.profile
        twin.sensor.on_video_frame(frame)
        del frame, pixels
        out = queue.wait_for_frame(1000)
        assert np.array_equal(np.asanyarray(out.get_data()), blank(7))
        assert (out.get_frame_number(), out.get_timestamp()) == (3, 5.0)
    finally:
        twin.sensor.stop()
        twin.sensor.close()


def test_the_twin_refuses_a_frame_of_the_wrong_size(twin: RealSenseTwin) -> None:
    with pytest.raises(ValueError, match="480x640x3 uint8"):
        twin.push(np.zeros((240, 320, 3), np.uint8), 0.0)
    with pytest.raises(ValueError, match="480x640x3 uint8"):
        twin.push(np.zeros((480, 640, 3), np.float32), 0.0)
