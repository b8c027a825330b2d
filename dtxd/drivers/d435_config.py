"""The D435 driver's settings, importable without pyrealsense2 (for the config file)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class D435Config:
    """Which D435 to open and which colour stream to run."""

    enabled: bool = True  # false: no camera (a model that needs no image, or an install without [camera])
    # camera_info.serial_number, or "twin:PATH" (a twin robot's camera socket); None: the only camera
    serial: str | None = None
    width: int = 640  # px, colour image width
    height: int = 480  # px, colour image height
    fps: int = 30  # frames/s, the colour stream's nominal rate
    queue_size: int = 4  # frames held for the listeners; beyond it the oldest is dropped and counted
    hold_frame_rate: bool = True  # auto-exposure priority off (where supported): exposure never slows fps
    stop_timeout: float = 1.0  # s, how long deactivate waits for the delivery thread to end
    background: str = ""  # the empty-scene picture of `dtxd camera background`; empty: in the state folder

    def __post_init__(self) -> None:
        # A queue of 0 drops every frame in the delivery callback: the daemon would only ever
        # see "no camera frame".
        if self.queue_size < 1:
            raise ValueError(f"d435.queue_size must be >= 1 frame, got {self.queue_size}")
        if min(self.width, self.height, self.fps) < 1:
            raise ValueError(f"d435.width, height and fps must be >= 1, got {self.width}x{self.height} @ {self.fps}")
        if not self.stop_timeout > 0:  # also refuses nan
            raise ValueError(f"d435.stop_timeout must be > 0 s, got {self.stop_timeout}")
