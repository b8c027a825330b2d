"""The one builder of the control task: the daemon, collect and both eval clocks make theirs here.

A run needs a `Policy` (the controller, and the perception and rate it runs with) and a robot
(the drivers in real time, or the MuJoCo world in lockstep); `build_task` puts them together
with the config's safety limits, staleness and horizon, the same way for every caller.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dtxd.config import Config
from dtxd.control.controllers import dtxnet
from dtxd.control.robot import DriverRobot, Observation, Robot, WorldRobot
from dtxd.control.safety import EstopLatch, Safety, SafetyConfig
from dtxd.control.task import Controller, ControlTask, LockstepClock, Staleness, TickRecord, WallClock
from dtxd.control.timeline import Pattern, Timeline
from dtxd.control.trained import Trained, trained_settings

if TYPE_CHECKING:  # torch: only a DTXNET policy needs it, and its caller has loaded the checkpoint
    from dtxd.dtxnet.checkpoint import Checkpoint

Listener = Callable[[TickRecord, Observation | None], None]
WATCHDOG_UNIT = 0.020  # s per unit of the servos' Bus Watchdog ([xm430] watchdog)
WATCHDOG_TICKS = 3  # control periods the Bus Watchdog must span at least: one late tick must not stop the arm


@dataclass(frozen=True)
class Policy:
    """What a run controls with: the controller, and the perception settings and rate it runs at."""

    controller: Controller
    trained: Trained
    checkpoint: Checkpoint | None = None  # the DTXNET model, None for the baselines and the oracle


def dtxnet_policy(cfg: Config, checkpoint: Checkpoint, override: bool = False) -> Policy:
    """A checkpoint's DTXNET under the config's [planner], with what it was trained with (dtxd.control.trained)."""
    trained = trained_settings(cfg, checkpoint, override)
    return Policy(dtxnet(checkpoint, cfg.control, cfg.planner, SafetyConfig.of(cfg)), trained, checkpoint)


def baseline_policy(cfg: Config, controller: Controller) -> Policy:
    """A controller without a model (silent, Type 0, babbling, the oracle): the config's perception and rate."""
    return Policy(controller, trained_settings(cfg, None))


def safety_for(cfg: Config, trained: Trained, latch: EstopLatch | None = None, brake: bool = True) -> Safety:
    """The config's safety layer at the run's rate; `brake` off only for the paper's babbling (see collect)."""
    limits = dataclasses.replace(SafetyConfig.of(cfg), period=1.0 / trained.rate, brake=brake)
    return Safety(limits, latch)


def driver_robot(cfg: Config, devices, trained: Trained) -> DriverRobot:
    """The drivers and their state cache, perceived as the policy was trained."""
    return DriverRobot(devices, trained.image, trained.calibration, cfg.sound.window)


def world_robot(cfg: Config, world, trained: Trained, render: bool = True) -> WorldRobot:
    """The MuJoCo world in lockstep, heard as late as the real-time path hears it (`[sound] lockstep_delay`)."""
    return WorldRobot(
        world, trained.image, trained.calibration, cfg.sound.window, render=render, audio_delay=cfg.sound.lockstep_delay
    )


def build_task(
    cfg: Config,
    robot: Robot,
    clock: WallClock | LockstepClock,
    policy: Policy,
    *,
    safety: Safety | None = None,
    timeline: Timeline | None = None,
    pattern: Pattern | None = None,
    listeners: Sequence[Listener] = (),
) -> ControlTask:
    """The control task of `policy` on `robot`: the config's horizon, staleness and (unless given) safety layer."""
    if not clock.lockstep:  # in lockstep no servo is driven: its watchdog does not matter
        check_watchdog(cfg, policy.trained.rate)
    d = cfg.daemon
    return ControlTask(
        robot,
        policy.controller,
        safety or safety_for(cfg, policy.trained),
        clock,
        policy.trained.rate,
        cfg.control.T_control,
        timeline=timeline or Timeline(),
        pattern=pattern or Pattern(),
        staleness=Staleness(d.stale_joints, d.stale_frame if robot.has_camera else math.inf, d.stale_audio),
        listeners=list(listeners),
    )


def check_watchdog(cfg: Config, rate: float) -> None:
    """ValueError unless the Bus Watchdog spans WATCHDOG_TICKS control periods at `rate` Hz.

    A shorter one expires between two ticks: the servos stop themselves at every tick (issue 23:
    20 ms against a 66 ms tick gave 108 expiries in 115 ticks). The rate is the run's (a
    checkpoint's), known only here, so the config loader cannot check it.
    """
    units = cfg.xm430.watchdog
    need = WATCHDOG_TICKS / rate
    if units * WATCHDOG_UNIT < need - 1e-9:
        least = math.ceil(need / WATCHDOG_UNIT - 1e-9)
        hint = f"set it to {least} or more" if least <= 127 else "the longest, 127 (2.54 s), is too short for it"
        raise ValueError(
            f"[xm430] watchdog = {units} ({units * 20} ms) is shorter than {WATCHDOG_TICKS} control periods"
            f" at {rate:g} Hz ({1e3 * need:.0f} ms): the servos would stop themselves between ticks; {hint}"
        )
