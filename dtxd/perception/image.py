"""Robot state from the camera (paper Sec. II-E-2): a 64x64 binary silhouette and its optical flow.

640x480 RGB -> resize to 64x64 -> background subtraction -> blur -> binarisation -> closing ->
opening, as in the paper; then dense Farneback flow between consecutive silhouettes. DTXNET's
input is (mask, flow x, flow y), 3x64x64; its predicted image is the mask alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SIZE = 64


@dataclass(frozen=True)
class ImageConfig:
    """Parameters of the silhouette and flow pipeline."""

    size: int = SIZE  # px, side of the square image DTXNET sees
    blur: int = 3  # px, Gaussian kernel after background subtraction (odd)
    threshold: int = 40  # 0-255: grey difference from the background that counts as arm
    morph: int = 3  # px, square kernel of the closing (fills gaps) and opening (drops specks)
    flow_scale: float = 4.0  # px/frame of flow that maps to 1.0 in the input tensor
    # Farneback: pyramid scale, levels, window, iterations, poly_n, poly_sigma (OpenCV's meaning)
    farneback: tuple[float, int, int, int, int, float] = (0.5, 2, 9, 3, 5, 1.1)

    def __post_init__(self) -> None:
        # OpenCV needs the int positions as ints; JSON and checkpoints may hand them over as floats.
        kinds = (float, int, int, int, int, float)
        if len(self.farneback) != len(kinds):
            raise ValueError(f"image.farneback needs {len(kinds)} values, got {len(self.farneback)}")
        object.__setattr__(self, "farneback", tuple(k(v) for k, v in zip(kinds, self.farneback, strict=True)))
        if self.size != SIZE:  # DTXNET's encoder and the dataset's arrays are 64 x 64
            raise ValueError(f"image.size must be {SIZE} px, got {self.size}")
        if self.blur < 1 or self.blur % 2 == 0:
            raise ValueError(f"image.blur must be an odd kernel size >= 1, got {self.blur}")
        if not 0 < self.threshold < 255:
            raise ValueError(f"image.threshold must be in 1..254, got {self.threshold}")
        if self.morph < 1:
            raise ValueError(f"image.morph must be a kernel size >= 1, got {self.morph}")


def _grey(frame: np.ndarray, size: int) -> np.ndarray:
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an HxWx3 uint8 RGB frame, got {frame.shape} {frame.dtype}")
    small = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)


def silhouette(frame: np.ndarray, background: np.ndarray, config: ImageConfig) -> np.ndarray:
    """The arm's binary mask (size x size uint8, 0 or 1) from an RGB frame and the empty scene."""
    return _silhouette(frame, _grey(background, config.size), config)


def _silhouette(frame: np.ndarray, background_grey: np.ndarray, config: ImageConfig) -> np.ndarray:
    diff = cv2.absdiff(_grey(frame, config.size), background_grey)
    blurred = cv2.GaussianBlur(diff, (config.blur, config.blur), 0)
    _, mask = cv2.threshold(blurred, config.threshold, 1, cv2.THRESH_BINARY)
    kernel = np.ones((config.morph, config.morph), np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)


def flow(previous: np.ndarray, mask: np.ndarray, config: ImageConfig) -> np.ndarray:
    """Dense Farneback flow from the previous mask to this one: (2, size, size) float32, scaled."""
    scale, levels, window, iterations, poly_n, poly_sigma = config.farneback
    f = cv2.calcOpticalFlowFarneback(
        previous * 255, mask * 255, None, scale, levels, window, iterations, poly_n, poly_sigma, 0
    )
    return np.moveaxis(f, 2, 0).astype(np.float32) / config.flow_scale


class ImagePipeline:
    """Turns each new frame into DTXNET's 3x64x64 input, remembering the previous mask."""

    def __init__(self, background: np.ndarray, config: ImageConfig | None = None) -> None:
        self.config = config or ImageConfig()
        self.background = background
        self._background_grey = _grey(background, self.config.size)  # once: the scene does not change
        self._previous: np.ndarray | None = None

    def __call__(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mask (uint8) and the flow (2 x size x size float32) of this frame."""
        return self.track(self.silhouette(frame))

    def silhouette(self, frame: np.ndarray) -> np.ndarray:
        """This frame's mask alone; the pipeline does not remember it."""
        return _silhouette(frame, self._background_grey, self.config)

    def track(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mask and its flow from the mask before; the masks must come in frame order."""
        prev = mask if self._previous is None else self._previous
        self._previous = mask
        return mask, flow(prev, mask, self.config)
