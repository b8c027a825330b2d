"""What every benchmark figure records: the machine, the library versions and the command."""

from __future__ import annotations

import os
import platform
import sys
from importlib.metadata import PackageNotFoundError, version

PACKAGES = ("dtxd", "mujoco", "numpy", "scipy", "torch", "opencv-python-headless", "eclipse-zenoh")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(pkg: str) -> str | None:
    try:
        return version(pkg)
    except PackageNotFoundError:
        return None


def describe() -> dict:
    """Machine, versions and command line of this process."""
    return {
        "machine": {
            "cpu": _cpu_model(),
            "cores": os.cpu_count(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "mujoco_gl": os.environ.get("MUJOCO_GL", "osmesa (sim.world default)"),
        },
        "versions": {p: _version(p) for p in PACKAGES},
        "command": " ".join([os.path.basename(sys.executable), *sys.orig_argv[1:]]),
    }
