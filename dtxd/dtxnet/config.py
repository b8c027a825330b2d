"""DTXNET's data collection, training and control settings, importable without torch (for the config file)."""

from __future__ import annotations

from dataclasses import dataclass

from dtxd.perception.task import ALPHA

# rad: the joints' physical range, shoulder and elbow: the arm's hard stops (the twin's are
# sim.params.WorldParams' shoulder_range +-1.8 and elbow_range +-2.3 rad) plus 0.2 rad for the
# stops' give. No joint can read outside it (dtxd.control.safety stops the arm if one does).
PHYSICAL_MIN, PHYSICAL_MAX = (-2.0, -2.5), (2.0, 2.5)
# rad the soft limits must stay inside the physical range: 0.05 rad inside the hard stops, so
# that no soft limit lies at or beyond a stop (issue 33: +-3.1 rad let the shoulder rest on its
# stop in `run`, with an excursion of 0 reported). `dtxd servo range` writes its margin (0.1 rad)
# inside the range a hand sweeps, which reaches a little past the stops (their give).
SOFT_MARGIN = 0.25


def soft_limits_problem(
    theta_min: tuple[float, ...],
    theta_max: tuple[float, ...],
    where: str,
    physical: tuple[tuple[float, ...], tuple[float, ...]] = (PHYSICAL_MIN, PHYSICAL_MAX),
) -> str:
    """Why soft limits lie outside the physical range less SOFT_MARGIN ('' when they are inside), naming the key."""
    for i, (lo, hi, floor, ceiling) in enumerate(zip(theta_min, theta_max, *physical, strict=False)):
        inside = (floor + SOFT_MARGIN, ceiling - SOFT_MARGIN)
        for key, value in (("theta_min", lo), ("theta_max", hi)):
            if not inside[0] <= value <= inside[1]:
                joint = ("shoulder", "elbow")[i] if i < 2 else f"joint {i}"
                return (
                    f"{where}.{key}[{i}] = {value:g} rad is outside the {joint}'s physical range"
                    f" [{floor:g}, {ceiling:g}] rad less {SOFT_MARGIN:g} rad: it must be in"
                    f" [{inside[0]:g}, {inside[1]:g}] rad (beyond, the arm rests on its hard stop in run)"
                )
    return ""


@dataclass(frozen=True)
class BabbleConfig:
    """Parameters of the random walk, defaults from the paper (Sec. III-B)."""

    du_max: float = 0.1  # N m, largest change per step
    u_min: float = -0.3  # N m
    u_max: float = 0.3  # N m
    theta_min: tuple[float, float] = (-1.2, -1.5)  # rad, shoulder and elbow soft limits
    theta_max: tuple[float, float] = (0.6, 1.5)  # rad


@dataclass(frozen=True)
class TrainConfig:
    """The paper's training settings (Sec. III-B), plus what it leaves open (batch, lr)."""

    T_train: int = 8  # steps unrolled per window (>= T_control)
    w_j: float = 1.0  # weight of L_j, the joint-state loss
    w_i: float = 30.0  # weight of L_i, the image loss
    w_o: float = 10.0  # weight of L_o, the task-state loss
    alpha: float = ALPHA  # weight of L_o on steps where the target o > 0
    epochs: int = 100
    train_fraction: float = 0.8  # first 80 % of each run by time trains, the rest validates
    batch_size: int = 64  # not given in the paper
    lr: float = 1e-3  # Adam's default; the paper names Adam only
    seed: int = 0
    threads: int = 2  # torch CPU threads: this machine's 2 cores
    device: str = "cpu"  # or "cuda"; deterministic only on the CPU
    history: int = 1  # ticks of s, o, u f_init sees (beyond the paper; 1: the paper's s(t) alone)

    def __post_init__(self) -> None:
        bad_sizes = self.T_train < 1 or self.epochs < 1 or self.batch_size < 1 or self.history < 1
        if bad_sizes or not 0 < self.train_fraction < 1:
            raise ValueError(f"bad training config: {self}")


@dataclass(frozen=True)
class ControlConfig:
    """The paper's control parameters (Sec. III-B); T_control may differ from T_train."""

    T_control: int = 8
    N1: int = 5
    N2: int = 5
    gamma_max: float = 0.3
    u_min: float = -0.3  # N m, every motor
    u_max: float = 0.3  # N m
    alpha: float = ALPHA

    def __post_init__(self) -> None:
        if self.T_control < 2:
            raise ValueError(f"T_control must be >= 2 (u_opt(i=1) is sent), got {self.T_control}")
        if self.N1 < 2 or self.N2 < 1 or self.gamma_max < 0 or self.u_min >= self.u_max:
            raise ValueError(f"bad control config: {self}")


PRESETS = ("paper", "ready")


@dataclass(frozen=True)
class PlannerConfig:
    """Which planner runs DTXNET at control time: the paper's, or the paper's with a ready posture.

    `paper` runs Sec. II-D at every tick, exactly as published. `ready` (beyond the paper) runs
    the same optimisation only while a target is in the horizon, and in between holds the arm at
    a ready pose with a PD command: with no target, every quiet sequence costs the same to
    L_control, so the paper's optimiser lets the arm drift past the soft limits, where the data
    is thin and no strike fits in the horizon.
    """

    preset: str = "ready"
    ready_kp: float = 0.3  # N m per rad from the ready pose
    ready_kd: float = 0.03  # N m per rad/s
    ready_pose: tuple[float, ...] = ()  # rad per motor; empty: the middle of the soft limits
    # `ready` only: the weight of L_control where no target is asked (the paper's loss: 1). That
    # loss charges a strike a tick off its target o^2 and a missed one alpha o_target^2, so it
    # strikes whenever a target is near, on the tick or not.
    quiet: float = 2.0  # README "Planner presets": 2 of 1-10, lockstep eval
    # `ready` only: a target costs the best o within this many ticks of it, and no o that near a
    # target costs anything (task_loss): a strike a tick off counts as on time, as the eval's hits
    # do. 0 is the paper's L_control (docs/experiments.md "A tolerant objective").
    tolerance: int = 0

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"planner preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
