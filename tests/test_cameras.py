"""`dtxd cameras`: RealSense devices with serial, firmware and USB type, told apart from an install without them."""

from __future__ import annotations

import subprocess
import sys

from dtxd.drivers.cameras import list_cameras
from dtxd.sim.rs_twin import D435_PRODUCT_ID, TWIN_FIRMWARE, TWIN_SERIAL, TWIN_USB, RealSenseTwin


def test_the_twin_is_listed_with_its_serial_firmware_and_usb_type() -> None:
    (camera,) = list_cameras([RealSenseTwin().device])
    assert (camera.serial, camera.firmware, camera.usb_type, camera.product_id) == (
        TWIN_SERIAL,
        TWIN_FIRMWARE,
        TWIN_USB,
        D435_PRODUCT_ID,
    )
    assert TWIN_SERIAL in camera.line() and "USB 3.2" in camera.line()


def test_dtxd_cameras_with_none_attached_says_so_and_exits_69() -> None:
    done = subprocess.run([sys.executable, "-m", "dtxd.cli", "cameras"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 69 and "no RealSense camera found" in done.stderr


def test_without_pyrealsense2_the_error_names_the_extra() -> None:
    # A Python whose pyrealsense2 cannot be imported, as on aarch64, where it has no wheels.
    code = "import sys; sys.modules['pyrealsense2'] = None; from dtxd.cli import main; sys.exit(main(['cameras']))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 69 and "pip install 'dtxd[camera]'" in done.stderr
