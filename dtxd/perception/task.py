"""The task state o from the band peak v (paper Sec. II-E-1), and its calibration from data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SoundCalibration:
    """v_thre: band peak that counts as a hit; v_ref: band peak that reads as o = 1."""

    v_thre: float
    v_ref: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.v_thre) and np.isfinite(self.v_ref)) or not 0 < self.v_thre < self.v_ref:
            raise ValueError(f"sound calibration needs 0 < v_thre < v_ref, got {self.v_thre}, {self.v_ref}")

    def task_state(self, v: np.ndarray | float) -> np.ndarray:
        """o = v / v_ref where v >= v_thre, else 0 (the English text's convention)."""
        v = np.asarray(v, dtype=float)
        return np.where(v >= self.v_thre, v / self.v_ref, 0.0)

    def as_dict(self) -> dict:
        return {"v_thre": self.v_thre, "v_ref": self.v_ref}


def calibrate(v: np.ndarray, noise_margin: float = 12.0) -> SoundCalibration:
    """v_thre and v_ref from the band peaks of a babbling run.

    Most steps of babbling are quiet, so the median of v is the noise floor, and noise peaks
    stay within a few times it; v_thre is `noise_margin` times the median. v_ref is the median
    band peak of the hits (the largest v of the two steps from each rise through v_thre), so
    that a typical hit reads o = 1 and the paper's targets up to 2 ask for a hit twice as loud.
    """
    v = np.asarray(v, dtype=float)
    v_thre = noise_margin * float(np.median(v))
    loud = v >= v_thre
    onsets = np.flatnonzero(loud[1:] & ~loud[:-1]) + 1
    if len(onsets) < 3 or loud.mean() > 0.5:
        raise ValueError(
            f"{len(onsets)} hits above v_thre = {v_thre:.4g} in {len(v)} steps: too few hits (or too "
            "much noise) to calibrate; record a babbling run that strikes the drum"
        )
    # A strike may land late in a window, so its loudest window is the onset or the next.
    peaks = [v[i : i + 2].max() for i in onsets]
    return SoundCalibration(v_thre=v_thre, v_ref=float(np.median(peaks)))
