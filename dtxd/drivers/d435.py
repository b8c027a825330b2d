"""Intel RealSense D435 colour camera driver, through the librealsense sensor API.

The driver opens the colour sensor directly (context -> device -> colour sensor -> open ->
start(callback)) rather than through `rs.pipeline`, so that a real D435 and the twin's
`pyrealsense2.software_device` (`sim.rs_twin`) go through exactly the same calls. It either
enumerates the cameras and picks one by serial number, or takes a device object it is given
(the twin); from there on the code is the same.

Threads: librealsense calls `_on_frame` on its own thread (for a software device, on the
thread that injects the frame). That callback only copies the pixels out, stamps the host
time, checks the frame counter and queues the frame; a driver-owned delivery thread hands the
frames to the listeners. A slow listener therefore never stalls librealsense, and a queue that
overflows drops its oldest frame and counts it.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from dtxd.drivers.base import DeviceNotFound, Driver, DriverError
from dtxd.drivers.d435_config import D435Config

try:
    import pyrealsense2 as rs
except ImportError:  # an install without the [camera] extra (no wheels for aarch64): said when a camera is opened
    rs = None

log = logging.getLogger(__name__)
MISSING = "the RealSense camera needs pyrealsense2, which is not installed: pip install 'dtxd[camera]'"


def require_realsense() -> None:
    """DriverError naming the missing extra, on an install without pyrealsense2."""
    if rs is None:
        raise DriverError(MISSING)


@dataclass(frozen=True)
class ColorFrame:
    """One colour image, copied out of librealsense (read-only), with the camera's frame counter."""

    image: np.ndarray  # height x width x 3 uint8, RGB
    frame_number: int  # the camera's frame counter (the twin's as pushed)
    domain: str  # librealsense timestamp domain of the sample's device_time, e.g. "hardware_clock"


@dataclass(frozen=True)
class D435Stats:
    """Frame counters since the driver was made."""

    received: int  # frames that librealsense handed to the driver
    delivered: int  # frames handed to the listeners
    dropped_gaps: int  # frame numbers that never arrived (camera, USB or librealsense drops)
    dropped_queue: int  # frames received but dropped because the listeners fell behind

    @property
    def dropped(self) -> int:
        """All frames lost: missing frame numbers plus queue overflows."""
        return self.dropped_gaps + self.dropped_queue


def _serial_of(device: rs.device) -> str:
    """A device's serial number, or "?" where it cannot tell (e.g. a camera in recovery mode)."""
    try:
        if device.supports(rs.camera_info.serial_number):
            return device.get_info(rs.camera_info.serial_number)
    except RuntimeError:
        pass
    return "?"


def _describe(profile: rs.stream_profile) -> str:
    """A stream profile as '640x480 rgb8 @ 30 fps'."""
    v = profile.as_video_stream_profile()
    return f"{v.width()}x{v.height()} {profile.format().name} @ {profile.fps()} fps"


class D435Driver(Driver):
    """The D435's colour stream as `Sample[ColorFrame]`s; device_time is the frame timestamp in s."""

    def __init__(
        self, config: D435Config | None = None, device: rs.device | None = None, name: str | None = None
    ) -> None:
        self.config = config or D435Config()
        super().__init__(name or ("d435" if self.config.serial is None else f"d435 {self.config.serial}"))
        # A given device (the twin) replaces enumeration; everything after it is shared.
        self._given_device = device
        self._device: rs.device | None = None
        self._sensor: rs.sensor | None = None
        self._profile: rs.video_stream_profile | None = None
        self._serial: str | None = None
        self._opened = False
        self._streaming = False
        self._pending: collections.deque[tuple[float, float, ColorFrame]] = collections.deque()
        self._cond = threading.Condition()
        self._running = False
        self._thread: threading.Thread | None = None
        self._last_number: int | None = None
        self._received = 0
        self._delivered = 0
        self._dropped_gaps = 0
        self._dropped_queue = 0

    # -- public ----------------------------------------------------------------------------
    @property
    def serial(self) -> str | None:
        """The serial number of the opened camera (None before configure)."""
        return self._serial

    @property
    def profile(self) -> rs.video_stream_profile | None:
        """The opened colour stream profile, with its intrinsics (None unless configured)."""
        return self._profile

    @property
    def stats(self) -> D435Stats:
        """A consistent snapshot of the frame counters."""
        with self._cond:
            return D435Stats(self._received, self._delivered, self._dropped_gaps, self._dropped_queue)

    # -- lifecycle hooks -------------------------------------------------------------------
    def _on_configure(self) -> None:
        """Find the camera, its colour sensor and the profile, and open the sensor."""
        require_realsense()
        cfg = self.config
        if self._given_device is not None:
            candidates = [self._given_device]
        else:
            try:
                candidates = list(rs.context().query_devices())
            except RuntimeError as exc:
                raise DriverError(f"cannot enumerate RealSense cameras: {exc}") from exc
        device = self._select(candidates)
        serial = _serial_of(device)
        label = f"D435 {serial}"
        sensor = self._color_sensor(device, label)
        profile = self._match_profile(sensor, label)
        if cfg.hold_frame_rate:
            self._hold_frame_rate(sensor, label)
        try:
            sensor.open(profile)
        except RuntimeError as exc:
            raise DriverError(f"{label}: cannot open the colour stream {_describe(profile)}: {exc}") from exc
        self._device, self._sensor, self._profile, self._serial = device, sensor, profile, serial
        self._opened = True
        log.info("%s: opened %s", label, _describe(profile))

    def _on_activate(self) -> None:
        """Start the delivery thread, then the colour stream into `_on_frame`."""
        assert self._sensor is not None
        self._last_number = None  # the camera's counter may restart with the stream
        with self._cond:
            self._pending.clear()
            self._running = True
        self._thread = threading.Thread(target=self._deliver, name=f"{self.name} delivery", daemon=True)
        self._thread.start()
        try:
            self._sensor.start(self._on_frame)
        except RuntimeError as exc:
            self._stop_delivery()
            raise DriverError(f"D435 {self._serial}: cannot start the colour stream: {exc}") from exc
        self._streaming = True

    def _on_deactivate(self) -> None:
        """Stop the stream, then the delivery thread."""
        self._stop_sensor()
        self._stop_delivery()

    def _on_close(self) -> None:
        """Stop whatever still runs and close the sensor; safe to call again."""
        # Also reached from ERROR, where the sensor may still stream: undo whatever was done.
        self._stop_sensor()
        self._stop_delivery()
        if self._opened and self._sensor is not None:
            self._opened = False
            try:
                self._sensor.close()
            except RuntimeError as exc:
                log.warning("D435 %s: sensor close failed: %s", self._serial, exc)
        self._sensor = None
        self._device = None
        self._profile = None

    # -- configure helpers -----------------------------------------------------------------
    def _select(self, devices: list[rs.device]) -> rs.device:
        """The device with the configured serial, or the only one; DeviceNotFound otherwise."""
        want = self.config.serial
        serials = [_serial_of(d) for d in devices]
        if not devices:
            what = "" if want is None else f" with serial {want}"
            raise DeviceNotFound(
                f"no RealSense camera{what}: none is attached "
                "(is it plugged in, and do the udev rules give this user access?)"
            )
        if want is None:
            if len(devices) > 1:
                raise DriverError(
                    f"{len(devices)} RealSense cameras found ({', '.join(serials)}); set D435Config.serial to pick one"
                )
            return devices[0]
        for device, serial in zip(devices, serials, strict=True):
            if serial == want:
                return device
        raise DeviceNotFound(f"no RealSense camera with serial {want}; found: {', '.join(serials)}")

    @staticmethod
    def _color_sensor(device: rs.device, label: str) -> rs.sensor:
        """The first sensor that offers a colour stream.

        `sensor.is_color_sensor()` is false for a software sensor, so the sensor is recognised
        by its profiles, which works for both.
        """
        sensors = list(device.query_sensors())
        for sensor in sensors:
            if any(p.stream_type() == rs.stream.color for p in sensor.get_stream_profiles()):
                return sensor
        names = ", ".join(s.get_info(rs.camera_info.name) for s in sensors) or "none"
        raise DriverError(f"{label}: no colour sensor (sensors: {names})")

    def _match_profile(self, sensor: rs.sensor, label: str) -> rs.video_stream_profile:
        """The colour profile of the configured size and rate in rgb8; DriverError lists the offers."""
        cfg = self.config
        want_key = (cfg.width, cfg.height, cfg.fps, rs.format.rgb8)
        offers = []
        for p in sensor.get_stream_profiles():
            if p.stream_type() != rs.stream.color or not p.is_video_stream_profile():
                continue
            v = p.as_video_stream_profile()
            if (v.width(), v.height(), p.fps(), p.format()) == want_key:
                return v
            offers.append(_describe(p))
        want = f"{cfg.width}x{cfg.height} rgb8 @ {cfg.fps} fps"
        raise DriverError(f"{label}: the colour sensor offers no {want}; it offers: {', '.join(sorted(set(offers)))}")

    @staticmethod
    def _hold_frame_rate(sensor: rs.sensor, label: str) -> None:
        """Turn auto-exposure priority off: with it on, a dim scene lowers the real camera's rate."""
        if not sensor.supports(rs.option.auto_exposure_priority):
            return
        try:
            sensor.set_option(rs.option.auto_exposure_priority, 0.0)
        except RuntimeError as exc:
            log.warning("%s: cannot turn auto-exposure priority off: %s", label, exc)

    # -- streaming -------------------------------------------------------------------------
    def _on_frame(self, frame: rs.frame) -> None:
        """librealsense's callback: copy the frame out, stamp, count and queue it; never block."""
        host_time = time.monotonic()
        try:
            image = np.array(frame.get_data(), dtype=np.uint8, copy=True)
            number = int(frame.get_frame_number())
            device_time = frame.get_timestamp() / 1000.0  # librealsense timestamps are ms
            domain = frame.get_frame_timestamp_domain().name
        except Exception as exc:
            self.fail(f"D435 {self._serial}: unreadable frame: {exc}")
            return
        cfg = self.config
        if image.shape != (cfg.height, cfg.width, 3):
            self.fail(f"D435 {self._serial}: frame of shape {image.shape}, expected {cfg.height}x{cfg.width}x3")
            return
        image.flags.writeable = False
        value = ColorFrame(image, number, domain)
        with self._cond:
            self._received += 1
            last = self._last_number
            # A counter that goes back means the stream restarted, not that frames were lost.
            if last is not None and number > last + 1:
                self._dropped_gaps += number - last - 1
            self._last_number = number
            if not self._running:
                return
            if len(self._pending) >= cfg.queue_size:
                self._pending.popleft()
                self._dropped_queue += 1
            self._pending.append((host_time, device_time, value))
            self._cond.notify()

    def _deliver(self) -> None:
        """The delivery thread: hand queued frames to the listeners until deactivated."""
        while True:
            with self._cond:
                while self._running and not self._pending:
                    self._cond.wait()
                if not self._running:
                    return
                host_time, device_time, value = self._pending.popleft()
                self._delivered += 1
            try:
                self._emit(device_time, value, host_time=host_time)
            except Exception:
                # A broken listener must not end delivery; listeners after it miss only this frame.
                log.exception("%s: a listener failed on frame %d", self.name, value.frame_number)

    def _stop_sensor(self) -> None:
        """Stop the colour stream if it runs."""
        if self._streaming and self._sensor is not None:
            self._streaming = False
            try:
                self._sensor.stop()  # pyrealsense2 releases the GIL here, so a callback in flight can finish
            except RuntimeError as exc:
                log.warning("D435 %s: sensor stop failed: %s", self._serial, exc)

    def _stop_delivery(self) -> None:
        """End the delivery thread and discard the frames it has not delivered."""
        with self._cond:
            self._running = False
            self._pending.clear()  # frames not yet delivered are discarded with the stream
            self._cond.notify_all()
        thread, self._thread = self._thread, None
        # A listener that deactivates the driver runs on the delivery thread: it cannot join itself.
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.config.stop_timeout)
            if thread.is_alive():
                log.warning("%s: a listener still runs after %.1f s", self.name, self.config.stop_timeout)
