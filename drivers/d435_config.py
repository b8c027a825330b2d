"""The D435 driver's settings, importable without pyrealsense2 (for the config file)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class D435Config:
    """Which D435 to open and which colour stream to run."""

    serial: str | None = None  # camera_info.serial_number; None: the only camera attached
    width: int = 640  # px, colour image width
    height: int = 480  # px, colour image height
    fps: int = 30  # frames/s, the colour stream's nominal rate
    queue_size: int = 4  # frames held for the listeners; beyond it the oldest is dropped and counted
    hold_frame_rate: bool = True  # auto-exposure priority off (where supported): exposure never slows fps
    stop_timeout: float = 1.0  # s, how long deactivate waits for the delivery thread to end
