"""The camera's empty-scene picture, the background of the silhouettes (paper Sec. III-A): captured, checked, stored.

On the robot it is taken once with `dtxd camera background`, with the arm out of the camera's
view and the drum and light as they will be: the median of N frames, so a passing shadow or
sensor noise does not stay in it. It is stored as a PNG in the state folder (beside the e-stop
latch), with a JSON of how it was taken; the daemon and `dtxd collect` load it whenever the
camera is opened, and refuse to start without it, naming the command.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from dtxd.config import Config, state_dir
from dtxd.drivers.base import DeviceNotFound, DriverError, Sample
from dtxd.drivers.d435 import D435Driver
from dtxd.drivers.d435_config import D435Config
from dtxd.versions import versions

COMMAND = "dtxd camera background"
# Exposure: a dark backdrop is good for silhouettes (the twin's scene is 93 % black), so only a
# picture with nothing lit is too dark; a washed-out one hides the arm against the scene.
LIT_LEVEL = 40  # grey level the brightest 1 % of the pixels must reach
WHITE = 0.10  # most of the picture that may be pure white
MOVED_LEVEL = 40  # grey levels a pixel may vary over the frames before it counts as moving
MOVED = 0.01  # most of the picture that may move during the capture


def background_path(cfg: Config) -> Path:
    """Where the robot's background is: [d435] background, else background-<robot>.png in the state folder."""
    return Path(cfg.d435.background) if cfg.d435.background else state_dir(cfg) / f"background-{cfg.robot.id}.png"


@dataclass(frozen=True)
class Quality:
    """What a capture's frames say about the picture."""

    frames: int
    width: int
    height: int
    mean: float  # grey level, 0-255
    lit: float  # grey level of the brightest 1 % of the pixels
    white: float  # fraction of pixels pure white
    moving: float  # fraction of pixels that changed by more than MOVED_LEVEL over the frames

    def problems(self, config: D435Config) -> list[str]:
        """Why the picture is not a usable background; empty when it is."""
        out = []
        if (self.width, self.height) != (config.width, config.height):
            out.append(f"{self.width}x{self.height} px, but [d435] asks {config.width}x{config.height}")
        if self.lit < LIT_LEVEL:
            out.append(f"too dark: the brightest pixels reach grey {self.lit:.0f} (at least {LIT_LEVEL}): light it")
        if self.white > WHITE:
            out.append(f"overexposed: {self.white:.0%} of the pixels are pure white (at most {WHITE:.0%})")
        if self.moving > MOVED:
            out.append(
                f"{self.moving:.1%} of the pixels moved during the capture (at most {MOVED:.0%}): "
                "is the arm still in view, or someone walking past?"
            )
        return out


def median(frames: list[np.ndarray]) -> tuple[np.ndarray, Quality]:
    """The per-pixel median of HxWx3 uint8 frames, and its quality."""
    stack = np.stack(frames)
    image = np.median(stack, axis=0).astype(np.uint8)
    grey = stack.mean(axis=3)
    h, w = image.shape[:2]
    lit = float(np.percentile(image.mean(axis=2), 99))
    white = float(np.mean(image.min(axis=2) == 255))
    moving = float(np.mean(grey.max(axis=0) - grey.min(axis=0) > MOVED_LEVEL))
    return image, Quality(len(frames), w, h, float(image.mean()), lit, white, moving)


def store(path: Path, image: np.ndarray, quality: Quality, serial: str | None) -> None:
    """Write the picture (PNG) and how it was taken (JSON beside it), each replaced in one rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"taken": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "serial": serial, **asdict(quality), "versions": versions()}
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"cannot encode the picture for {path}")
    for target, data in ((path, png.tobytes()), (path.with_suffix(".json"), json.dumps(meta, indent=2).encode())):
        tmp = target.with_name(f".{target.name}.new")
        tmp.write_bytes(data)
        os.replace(tmp, target)


def load(cfg: Config) -> np.ndarray:
    """The stored background as HxWx3 RGB; a DriverError naming the command to run if it is missing or wrong."""
    path = background_path(cfg)
    c = cfg.d435
    if not path.is_file():
        raise DriverError(
            f"no background frame at {path}: the silhouettes need the empty scene; with the arm out of the camera's "
            f"view, run `{COMMAND}` (docs/install.md)"
        )
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DriverError(f"{path}: not a readable picture; take it again with `{COMMAND}`")
    if image.shape != (c.height, c.width, 3):
        raise DriverError(
            f"{path}: {image.shape[1]}x{image.shape[0]} px, but the camera runs at {c.width}x{c.height}; "
            f"take it again with `{COMMAND}`"
        )
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@contextlib.contextmanager
def camera_device(config: D435Config) -> Iterator[object | None]:
    """The librealsense device a `twin:PATH` serial names, hosted here while inside; None for a real camera."""
    from dtxd.sim.rs_link import socket_of  # a plain module: no physics, no camera SDK

    path = socket_of(config.serial)
    if path is None:
        yield None
        return
    from dtxd.sim.rs_link import RemoteCamera

    try:
        remote = RemoteCamera(path)
    except ConnectionError as exc:
        raise DeviceNotFound(f"[d435] serial {config.serial!r}: {exc} (is `dtxd twin` running?)") from None
    with remote:
        yield remote.device


def capture(config: D435Config, frames: int, timeout: float = 10.0) -> tuple[np.ndarray, Quality, str | None]:
    """Open the camera alone, take `frames` frames, close it: their median, its quality and the camera's serial."""
    got: list[np.ndarray] = []
    done = threading.Event()

    def take(sample: Sample) -> None:
        if len(got) < frames:
            got.append(sample.value.image.copy())
        if len(got) >= frames:
            done.set()

    with camera_device(config) as device:
        cam = D435Driver(config, device=device)
        cam.add_listener(take)
        try:
            cam.configure()
            cam.activate()
            if not done.wait(timeout):
                raise DriverError(f"the camera gave {len(got)} of {frames} frames in {timeout:g} s")
        finally:
            cam.close()
    image, quality = median(got)
    return image, quality, cam.serial
