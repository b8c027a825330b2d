"""The task state o (paper Sec. II-E-1): o from the band peak v, hit onsets, and the loss L_o.

The one definition of each: the control loop, training, the control optimiser, the metrics
and the oracle all use these. Nothing here imports torch, so the config can import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    import torch

ALPHA = 10.0  # the paper's alpha: L_o weighs the steps where a hit is asked (o_target > 0) this much
Array = TypeVar("Array", np.ndarray, "torch.Tensor")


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


# A new strike on a drum that still rings: a ringing drum's o only falls from tick to tick
# (hardware.md "Sound"), so o climbing to RISE_RATIO times the tick before, and by RISE_MIN
# (the smallest o a hit from silence reads, well above the noise), is a new strike.
RISE_RATIO = 1.2
RISE_MIN = 0.05


def onsets(o: ArrayLike, before: float = 0.0, before_onset: bool = False) -> np.ndarray:
    """Ticks where a hit begins: o rises from 0, or rises clearly (RISE_RATIO, RISE_MIN) on a ringing drum.

    A rise on the tick right after an onset is that strike's fuller window (one that lands late
    in a window reads fully in the next, see `hit_volume`), not a new hit. `before` is o of the
    tick before o[0] and `before_onset` whether that tick was an onset, to continue a stream.
    """
    o = np.asarray(o, dtype=float)
    prev = np.concatenate([[before], o[:-1]])
    hit = (o > 0) & ~(prev > 0)
    rise = (prev > 0) & (o >= RISE_RATIO * prev) & (o - prev >= RISE_MIN)
    for k in np.flatnonzero(rise):  # in order: whether the tick before was an onset is decided first
        hit[k] = not (hit[k - 1] if k else before_onset)
    return np.flatnonzero(hit)


def hit_volume(o: np.ndarray, onset: int) -> float:
    """A hit's volume: its loudest window, the onset or the next (a strike may land late in one)."""
    return float(np.max(o[onset : onset + 2]))


def task_loss(
    o_target: Array, o: Array, alpha: float = ALPHA, dim: int | None = None, quiet: float = 1.0, tolerance: int = 0
) -> Array:
    """L_o (eq. loss): alpha (o_target - o)^2 where o_target > 0, else (o_target - o)^2, averaged.

    Numpy arrays (metrics, oracle) or torch tensors (training, the control optimiser). `dim`
    keeps the other dimensions: one loss per candidate sequence at control time. `quiet`
    weighs the steps without a target (1 in the paper; PlannerConfig.quiet). With `tolerance`
    k > 0 (beyond the paper; PlannerConfig.tolerance) a target costs its best o within k steps
    of it, and no o within k steps of a target costs anything: a strike k steps off counts as
    on time, as the eval's hits do.
    """
    asked = o_target > 0
    if tolerance == 0:
        # where(asked, alpha, quiet) spelt with operators that numpy and torch share, exactly as where.
        weight = alpha * asked + quiet * ~asked
        squared = weight * (o_target - o) ** 2
    else:
        squared = _tolerant(o_target, o, asked, alpha, quiet, tolerance)
    return squared.mean() if dim is None else squared.mean(dim)


def _tolerant(o_target: Array, o: Array, asked: Array, alpha: float, quiet: float, k: int) -> Array:
    """Per step: alpha times the best (o_target - o)^2 within k steps at a target, quiet o^2 away from every target."""
    steps = o.shape[-1]
    best, near = None, asked
    for d in range(-k, k + 1):
        index = np.clip(np.arange(steps) + d, 0, steps - 1)  # the horizon's edge stands in for steps past it
        error = (o_target - o[..., index]) ** 2
        best = error if best is None else (best + error - abs(best - error)) / 2  # min, in numpy and torch alike
        near = near | asked[..., index]
    return alpha * asked * best + quiet * ~near * o**2


def calibrate(v: np.ndarray, noise_margin: float = 12.0) -> SoundCalibration:
    """v_thre and v_ref from the band peaks of a babbling run.

    Most steps of babbling are quiet, so the median of v is the noise floor, and noise peaks
    stay within a few times it; v_thre is `noise_margin` times the median. v_ref is the median
    volume of the hits (rises through v_thre), so that a typical hit reads o = 1 and the
    paper's targets up to 2 ask for a hit twice as loud.
    """
    v = np.asarray(v, dtype=float)
    v_thre = noise_margin * float(np.median(v))
    loud = v >= v_thre
    hits = onsets(loud)  # on the 0/1 loudness: rises through v_thre only
    if len(hits) < 3 or loud.mean() > 0.5:
        raise ValueError(
            f"{len(hits)} hits above v_thre = {v_thre:.4g} in {len(v)} steps: too few hits (or too "
            "much noise) to calibrate; record a babbling run that strikes the drum"
        )
    return SoundCalibration(v_thre=v_thre, v_ref=float(np.median([hit_volume(v, i) for i in hits])))
