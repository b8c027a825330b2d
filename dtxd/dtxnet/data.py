"""Training windows from recorded runs (paper Sec. II-C): s_init(t), u(t..t+T-1) -> s, o(t+1..t+T).

With a history of K > 1 ticks (beyond the paper, dtxd.dtxnet.model), s_init(t) also holds the
rows [s; o; u(tau-1)] of tau = t-K+1..t, so a window needs the K steps before t. A window whose
history would reach before its run's start, across the train/validation split or across a gap
in time is dropped, never padded: padding would teach the model a rest the arm never had.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from dtxd.dataset import Run, check_numbers
from dtxd.perception.task import SoundCalibration


@dataclass(frozen=True)
class Normalisation:
    """Joint-state mean and std, fitted on the training split only."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, joints: np.ndarray) -> Normalisation:
        return cls(joints.mean(axis=0), np.maximum(joints.std(axis=0), 1e-6))

    def apply(self, joints: np.ndarray) -> np.ndarray:
        return (joints - self.mean) / self.std

    def invert(self, joints: np.ndarray) -> np.ndarray:
        return joints * self.std + self.mean

    def as_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))


@dataclass
class Windows:
    """All runs as flat tensors, and the start steps of the train and validation windows."""

    joints: torch.Tensor  # (N, 6) normalised
    image: torch.Tensor  # (N, 3, 64, 64): mask, flow x, flow y
    mask: torch.Tensor  # (N, 1, 64, 64): the image DTXNET predicts
    u: torch.Tensor  # (N, 2)
    o: torch.Tensor  # (N, 1)
    train: np.ndarray  # start steps of training windows
    val: np.ndarray  # start steps of validation windows
    horizon: int
    normalisation: Normalisation
    history: int = 1  # ticks of s, o and u before each start that `batch` gives (1: none)

    def to(self, device: str) -> Windows:
        """The same windows with their tensors on `device`."""
        if device == "cpu":
            return self
        moved = {k: getattr(self, k).to(device) for k in ("joints", "image", "mask", "u", "o")}
        return dataclasses.replace(self, **moved)

    def batch(self, starts: np.ndarray) -> dict[str, torch.Tensor]:
        """Inputs at t and targets over t+1..t+T for each start step t."""
        steps = torch.as_tensor(starts)[:, None] + torch.arange(self.horizon + 1)[None, :]  # (B, T+1)
        steps = steps.to(self.joints.device)
        b = {
            "joints": self.joints[steps[:, 0]],
            "image": self.image[steps[:, 0]],
            "u": self.u[steps[:, :-1]],
            "target_joints": self.joints[steps[:, 1:]],
            "target_mask": self.mask[steps[:, 1:]],
            "target_o": self.o[steps[:, 1:]],
        }
        if self.history > 1:
            b["history"] = self.history_rows(steps[:, 0])
        return b

    def history_rows(self, starts: torch.Tensor) -> torch.Tensor:
        """(B, K, 9): [s(tau) normalised; o(tau); u(tau-1)] for tau = t-K+1..t of each start t."""
        back = starts[:, None] + torch.arange(1 - self.history, 1, device=starts.device)[None, :]
        return torch.cat([self.joints[back], self.o[back], self.u[back - 1]], dim=-1)


# The arrays training reads; o comes from v and the calibration (a run's own o may be NaN).
USED = ("time", "angle", "velocity", "torque", "command", "flow", "v")


def _clean_starts(time: np.ndarray, horizon: int, tolerance: float = 1.5) -> np.ndarray:
    """For each start step, whether its horizon + 1 steps follow each other by one period."""
    dt = np.diff(time)
    gap = dt > tolerance * np.median(dt)
    gaps_before = np.concatenate([[0], np.cumsum(gap)])  # gaps among the transitions before step i
    return gaps_before[horizon:] - gaps_before[:-horizon] == 0  # (n - horizon,)


def lookback(history: int) -> int:
    """Steps a window reads before its start t: u(t-K) is the command of the oldest row, t-K+1."""
    return history if history > 1 else 0


def split_windows(
    runs: list[Run], horizon: int, calibration: SoundCalibration, train_fraction: float, history: int = 1
) -> Windows:
    """Concatenate runs; per run, the first `train_fraction` by time trains, the rest validates.

    No window crosses the split, the boundary between two runs, or a gap in time: a step the
    collection skipped after an overrun would teach the model that two periods are one. With
    `history` K > 1 the same holds for the K steps before each window's start.
    """
    joints, masks, flows, u, o, train, val, train_rows = [], [], [], [], [], [], [], []
    offset, back = 0, lookback(history)
    for run in runs:
        check_numbers(run, USED)
        n = run.n_steps
        split = round(n * train_fraction)
        if min(split, n - split) < back + horizon + 1:
            raise ValueError(
                f"{run.path}: {n} steps are too few for windows of {horizon} (history {history}) "
                "on both sides of the split"
            )
        a = run.arrays
        joints.append(run.joint_state.astype(np.float32))
        masks.append(a["image"])
        flows.append(a["flow"])
        u.append(a["command"].astype(np.float32))
        o.append(calibration.task_state(a["v"]).astype(np.float32))
        clean = _clean_starts(np.asarray(a["time"]), back + horizon)  # clean[t - back]: window of start t
        train.append(offset + back + np.flatnonzero(clean[: split - horizon - back]))
        val.append(offset + split + back + np.flatnonzero(clean[split : n - horizon - back]))
        if not (len(train[-1]) and len(val[-1])):
            raise ValueError(
                f"{run.path}: gaps in time leave no whole window of {horizon} steps on a side of the split"
            )
        train_rows.append(offset + np.arange(split))
        offset += n
    all_joints = np.concatenate(joints)
    norm = Normalisation.fit(all_joints[np.concatenate(train_rows)])
    mask = torch.from_numpy(np.concatenate(masks)).float()[:, None]
    flow = torch.from_numpy(np.concatenate(flows).astype(np.float32))
    return Windows(
        joints=torch.from_numpy(norm.apply(all_joints).astype(np.float32)),
        image=torch.cat([mask, flow], dim=1),
        mask=mask,
        u=torch.from_numpy(np.concatenate(u)),
        o=torch.from_numpy(np.concatenate(o))[:, None],
        train=np.concatenate(train),
        val=np.concatenate(val),
        horizon=horizon,
        normalisation=norm,
        history=history,
    )
