"""The paper's experiment metrics on per-tick sequences of target and measured task state."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Scores:
    """How well a run of control met its targets."""

    score: float  # mean L_o^control with the measured o (the paper's "average loss")
    precision: float  # matched measured hits / measured hits
    recall: float  # matched targets / targets
    f1: float
    volume_error: float  # mean |o_target - o| over matched hits (nan when none)
    unrequested_per_min: float  # measured hits matching no target, per minute
    n_targets: int  # ticks with a target
    n_hits: int  # measured hit onsets

    def as_dict(self) -> dict:
        return asdict(self)


def control_loss(target: np.ndarray, measured: np.ndarray, alpha: float = 10.0) -> float:
    """Mean over ticks of alpha (o_t - o)^2 where o_t > 0, else (o_t - o)^2."""
    t, m = np.asarray(target, float), np.asarray(measured, float)
    weight = np.where(t > 0, alpha, 1.0)
    return float(np.mean(weight * (t - m) ** 2))


def onsets(measured: np.ndarray) -> np.ndarray:
    """Ticks where the measured sound rises from 0 (a hit's first loud window)."""
    loud = np.asarray(measured) > 0
    return np.flatnonzero(loud & ~np.concatenate([[False], loud[:-1]]))


def match(targets: np.ndarray, hits: np.ndarray, tolerance: int = 1) -> list[tuple[int, int]]:
    """Pairs (target tick, hit tick) within +-tolerance, each used once, nearest first."""
    pairs = sorted((abs(h - t), t, h) for t in targets for h in hits if abs(h - t) <= tolerance)
    used_t, used_h, out = set(), set(), []
    for _, t, h in pairs:
        if t not in used_t and h not in used_h:
            used_t.add(t)
            used_h.add(h)
            out.append((t, h))
    return sorted(out)


def score(target: np.ndarray, measured: np.ndarray, rate: float, alpha: float = 10.0, tolerance: int = 1) -> Scores:
    """All metrics of one run: the per-tick target and measured o, at `rate` Hz."""
    target, measured = np.asarray(target, float), np.asarray(measured, float)
    wanted, got = np.flatnonzero(target > 0), onsets(measured)
    pairs = match(wanted, got, tolerance)
    precision = len(pairs) / len(got) if len(got) else 0.0
    recall = len(pairs) / len(wanted) if len(wanted) else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    # A hit's volume is its loudest window: the onset or the next (a strike may land late in one).
    errors = [abs(target[t] - measured[h : h + 2].max()) for t, h in pairs]
    minutes = len(target) / rate / 60.0
    return Scores(
        score=control_loss(target, measured, alpha),
        precision=precision,
        recall=recall,
        f1=f1,
        volume_error=float(np.mean(errors)) if errors else float("nan"),
        unrequested_per_min=(len(got) - len(pairs)) / minutes if minutes else 0.0,
        n_targets=len(wanted),
        n_hits=len(got),
    )
