"""The paper's experiment metrics on per-tick sequences of target and measured task state."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dtxd.perception.task import ALPHA, hit_volume, onsets, task_loss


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


def score(target: np.ndarray, measured: np.ndarray, rate: float, alpha: float = ALPHA, tolerance: int = 1) -> Scores:
    """All metrics of one run: the per-tick target and measured o, at `rate` Hz."""
    target, measured = np.asarray(target, float), np.asarray(measured, float)
    wanted, got = np.flatnonzero(target > 0), onsets(measured)
    pairs = match(wanted, got, tolerance)
    precision = len(pairs) / len(got) if len(got) else 0.0
    recall = len(pairs) / len(wanted) if len(wanted) else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    errors = [abs(target[t] - hit_volume(measured, h)) for t, h in pairs]
    minutes = len(target) / rate / 60.0
    return Scores(
        score=float(task_loss(target, measured, alpha)),
        precision=precision,
        recall=recall,
        f1=f1,
        volume_error=float(np.mean(errors)) if errors else float("nan"),
        unrequested_per_min=(len(got) - len(pairs)) / minutes if minutes else 0.0,
        n_targets=len(wanted),
        n_hits=len(got),
    )
