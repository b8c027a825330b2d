"""Library versions, recorded in every checkpoint, dataset and result file."""

from __future__ import annotations

import platform
from importlib.metadata import PackageNotFoundError, version

PACKAGES = (
    "dtxd",
    "torch",
    "numpy",
    "mujoco",
    "opencv-python-headless",
    "zarr",
    "scipy",
    "dynamixel-sdk",
    "pyrealsense2",
    "sounddevice",
    "eclipse-zenoh",
)


def _version(pkg: str) -> str | None:
    try:
        return version(pkg)
    except PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    """Python and the installed versions of the libraries dtxd depends on."""
    return {"python": platform.python_version(), **{p: _version(p) for p in PACKAGES}}
