"""`dtxd cameras`: the RealSense devices attached, with serial number, firmware and USB type."""

from __future__ import annotations

from dataclasses import dataclass

from dtxd.drivers import d435


@dataclass(frozen=True)
class Camera:
    """One RealSense device as librealsense describes it ("?" where it cannot tell)."""

    name: str
    serial: str
    firmware: str
    usb_type: str  # "3.2", "2.1", ...: a D435 on USB 2 delivers fewer and smaller frames
    product_id: str

    def line(self) -> str:
        return f"{self.serial}  {self.name}  firmware {self.firmware}  USB {self.usb_type}  product {self.product_id}"


def _info(device, field: str) -> str:
    key = getattr(d435.rs.camera_info, field)
    try:
        return device.get_info(key) if device.supports(key) else "?"
    except RuntimeError:  # a camera in recovery mode answers some fields only
        return "?"


def describe(device) -> Camera:
    """A librealsense device (a camera, or the twin's software device) as a Camera."""
    fields = ("name", "serial_number", "firmware_version", "usb_type_descriptor", "product_id")
    return Camera(*(_info(device, f) for f in fields))


def list_cameras(devices: list | None = None) -> list[Camera]:
    """The cameras librealsense finds (or `devices`); DriverError without pyrealsense2 or a working context."""
    d435.require_realsense()
    if devices is None:
        try:
            devices = list(d435.rs.context().query_devices())
        except RuntimeError as exc:
            raise d435.DriverError(f"cannot enumerate RealSense cameras: {exc}") from exc
    return [describe(d) for d in devices]
