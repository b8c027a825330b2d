"""The D435's twin at the transport boundary: a `pyrealsense2.software_device`.

The twin is a librealsense device with one colour sensor (rgb8 at the camera's size and the
configured rate, with the pinhole intrinsics of the MuJoCo camera). `push()` injects a
rendered frame with a frame number and timestamp; whoever opened and started the sensor (the
D435 driver, unchanged) receives it through librealsense exactly as from the camera. The twin
knows nothing about the driver.

Memory: pyrealsense2 (checked on 2.59) copies the pixels into a buffer of its own when
`software_video_frame.pixels` is set, and librealsense frees that buffer when the last
reference to the frame goes, so the caller's array may change as soon as `push()` returns.
Setting `pixels` a second time on the same `software_video_frame` would free the buffer of
a frame already handed over, so `push()` makes a fresh one for every frame.
"""

from __future__ import annotations

import math

import numpy as np
import pyrealsense2 as rs

from dtxd.sim.params import CameraParams

TWIN_NAME = "Intel RealSense D435 (dtxd twin)"
TWIN_SERIAL = "twin-d435"
SENSOR_NAME = "RGB Camera"  # what a real D435 calls its colour sensor
D435_PRODUCT_ID = "0B07"  # USB product id of the D435
TWIN_FIRMWARE = "5.16.0.1"  # a D435 firmware of the twin's time, for `dtxd cameras`
TWIN_USB = "3.2"  # the USB type a D435 reports on a USB 3 port


def pinhole_intrinsics(camera: CameraParams) -> rs.intrinsics:
    """The librealsense intrinsics of the MuJoCo camera: square pixels, centred, no distortion."""
    intr = rs.intrinsics()
    intr.width, intr.height = camera.width, camera.height
    # MuJoCo's fovy is the vertical field of view; pixels are square.
    f = 0.5 * camera.height / math.tan(math.radians(camera.fovy) / 2.0)
    intr.fx = intr.fy = f
    intr.ppx, intr.ppy = camera.width / 2.0, camera.height / 2.0
    intr.model = rs.distortion.none
    intr.coeffs = [0.0] * 5
    return intr


class RealSenseTwin:
    """A software D435 with one colour sensor, fed frame by frame with `push()`."""

    def __init__(self, camera: CameraParams | None = None, fps: int = 30, serial: str = TWIN_SERIAL) -> None:
        self.camera = camera or CameraParams()
        self.fps = fps  # frames/s, the rate the stream profile advertises
        self.serial = serial
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, TWIN_NAME)
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.device.register_info(rs.camera_info.product_line, "D400")
        self.device.register_info(rs.camera_info.product_id, D435_PRODUCT_ID)
        self.device.register_info(rs.camera_info.firmware_version, TWIN_FIRMWARE)
        self.device.register_info(rs.camera_info.usb_type_descriptor, TWIN_USB)
        self.sensor = self.device.add_sensor(SENSOR_NAME)
        self.intrinsics = pinhole_intrinsics(self.camera)
        stream = rs.video_stream()
        stream.type = rs.stream.color
        stream.index = 0
        stream.uid = 0
        stream.width, stream.height = self.camera.width, self.camera.height
        stream.fps = fps
        stream.bpp = 3
        stream.fmt = rs.format.rgb8
        stream.intrinsics = self.intrinsics
        # on_video_frame needs the video profile, not the base stream_profile it is returned as.
        self.profile: rs.video_stream_profile = self.sensor.add_video_stream(stream).as_video_stream_profile()
        self.next_frame_number = 0  # the frame number that the next push gets by default
        self.pushed = 0  # frames pushed so far

    def push(self, image: np.ndarray, timestamp_s: float, frame_number: int | None = None) -> int:
        """Inject one HxWx3 uint8 RGB frame taken at `timestamp_s` (s); returns its frame number.

        `frame_number` defaults to one more than the last; pass a larger one to make a gap.
        Without a started sensor librealsense drops the frame, as a camera nobody reads.
        """
        h, w = self.camera.height, self.camera.width
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            # librealsense reads height x stride bytes whatever it is given: check first.
            raise ValueError(f"expected a {h}x{w}x3 uint8 image, got {image.shape} {image.dtype}")
        number = self.next_frame_number if frame_number is None else int(frame_number)
        frame = rs.software_video_frame()
        # The binding memcpy()s the raw buffer, so a strided view would come out scrambled.
        frame.pixels = np.ascontiguousarray(image)
        frame.bpp = 3
        frame.stride = w * 3
        frame.timestamp = timestamp_s * 1000.0  # librealsense timestamps are ms
        frame.domain = rs.timestamp_domain.hardware_clock  # the sim clock is the device's own clock
        frame.frame_number = number
        frame.profile = self.profile
        self.sensor.on_video_frame(frame)
        self.next_frame_number = number + 1
        self.pushed += 1
        return number
