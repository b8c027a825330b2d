"""`dtxd servo jog`: a short, small torque pulse on each joint in turn, and which way it went.

For each servo of `[xm430] ids`: torque off, current mode, a Bus Watchdog of `WATCHDOG` (so a
killed jog stops the servo within 0.2 s), then `+torque` N m for `seconds`, torque off, and
`-torque` N m for `seconds`, torque off, so the joint ends about where it was. Present Position
says how far the joint turned and whether its encoder counts with its current.

Which way is positive for the model is a matter of how the servo is mounted, which no encoder
can tell: dtxd's arm (and its twin, whose world the shipped models learned) has positive
counter-clockwise seen from above, the stick towards the drum head. After each positive push
the builder, told which joint to watch, is asked whether it went that way (unless `--yes`); a joint that went the
other way gets what to change: the servo's Drive Mode reverse bit, or the servo turned over.
Torque is off after every pulse and on every way out (`dtxd.bringup.limp_bus`).
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from dtxd.bringup import angle_of, joint_name, limp_bus
from dtxd.drivers.base import DriverError, HardwareFault
from dtxd.drivers.xm430 import XM430Config
from dtxd.drivers.xm430_setup import SetupBus
from dtxd.drivers.xm430_table import (
    ADDR_BUS_WATCHDOG,
    ADDR_DRIVE_MODE,
    ADDR_GOAL_CURRENT,
    ADDR_HARDWARE_ERROR,
    ADDR_OPERATING_MODE,
    ADDR_PRESENT_POSITION,
    ADDR_TORQUE_ENABLE,
    MODE_CURRENT,
    hardware_error_meaning,
)

TORQUE = 0.06  # N m of a pulse (--torque): a fifth of dtxd's 0.3 N m limit
SECONDS = 0.2  # s of a pulse (--seconds): the twin's joints turn 0.1-0.2 rad
MAX_SECONDS = 1.0
SETTLE = 0.3  # s watched after a pulse, torque off, while the joint coasts
MOVED = 0.02  # rad: less than this is no motion
WATCHDOG = 10  # Bus Watchdog units (20 ms) during a pulse: a jog that dies stops the servo in 0.2 s
POSITIVE = "counter-clockwise seen from above (the stick towards the drum head)"
REVERSE_BIT = 0x01  # Drive Mode (10) bit 0


@dataclass(frozen=True)
class Jog:
    """One joint's two pulses: how far it turned (rad, signed extremes) and what the builder saw."""

    index: int
    dxl_id: int
    torque: float
    up: float  # under +torque
    down: float  # under -torque
    seen: bool | None  # the builder saw the positive push go counter-clockwise; None: not asked
    reversed_mode: bool  # Drive Mode's reverse bit was set

    @property
    def moved(self) -> bool:
        return abs(self.up) >= MOVED or abs(self.down) >= MOVED

    @property
    def counts_with_current(self) -> bool:
        return self.up >= MOVED or self.down <= -MOVED

    def lines(self) -> list[str]:
        name = f"{joint_name(self.index)}, servo {self.dxl_id}"
        pushes = f"{self.up:+.3f} rad under {self.torque:+.2f} N m, {self.down:+.3f} rad under {-self.torque:+.2f} N m"
        if not self.moved:
            return [
                f"{name}: did not move ({pushes}): it is blocked, pressed into a stop, or its friction is more"
                f" than {self.torque:g} N m (try --torque {min(2 * self.torque, 0.3):g}); its direction is not known"
            ]
        if not self.counts_with_current:
            return [f"{name}: {pushes}: it turned against its current; something else moved it: try again"]
        out = [f"{name}: {pushes}: its encoder counts with its current"]
        now = "reverse" if self.reversed_mode else "normal"
        if self.seen is None:
            out.append(f"  check by eye: under + it must turn {POSITIVE} (run without --yes to be asked)")
        elif self.seen:
            out.append(f"  it turned {POSITIVE}: the model's positive direction (Drive Mode {now})")
        else:
            flip = "clear" if self.reversed_mode else "set"
            out.append(
                f"  it turned the other way: the model's negative; {flip} Drive Mode (address 10) bit 0 (reverse) of"
                f" servo {self.dxl_id}, or turn the servo over; then run `dtxd servo zero` and `dtxd servo range` again"
                " (note: `dtxd servo setup` writes Drive Mode 0 back)"
            )
        return out


def jog_command(
    cfg: XM430Config,
    torque: float = TORQUE,
    seconds: float = SECONDS,
    yes: bool = False,
    answer: Callable[[], str] = input,
) -> int:
    """`dtxd servo jog`: pulse every joint, print what it did; DriverError (69) when one did not move."""
    if not 0 < torque <= cfg.torque_limit:  # also refuses nan
        raise ValueError(f"--torque must be in (0, {cfg.torque_limit:g}] N m ([xm430] torque_limit), got {torque}")
    if not 0.05 <= seconds <= MAX_SECONDS:
        raise ValueError(f"--seconds must be 0.05..{MAX_SECONDS:g} s, got {seconds}")
    if not yes:
        print(
            f"Each joint in turn gets {torque:+g} N m then {-torque:+g} N m for {seconds:g} s (torque off between"
            " and after): keep hands, cables and the drum clear of the arm. Enter to start, Ctrl-C to stop.",
            file=sys.stderr,
        )
        _ask(answer)

    def watch(index: int) -> None:
        if not yes:
            print(f"Watch {joint_name(index)}: Enter to push it", file=sys.stderr)
            _ask(answer)

    def asked(index: int) -> bool | None:
        if yes:
            return None
        print(f"Did {joint_name(index)} turn {POSITIVE}? [y/n]", file=sys.stderr)
        while True:
            reply = _ask(answer).strip().lower()
            if reply in ("y", "yes", "n", "no"):
                return reply.startswith("y")
            print("answer y or n", file=sys.stderr)

    jogs = []
    with limp_bus(cfg) as bus:
        for dxl_id in cfg.ids:
            _ready(bus, dxl_id)
        for index, dxl_id in enumerate(cfg.ids):
            watch(index)
            jog = _jog(bus, cfg, index, dxl_id, torque, seconds, asked)
            jogs.append(jog)
            for line in jog.lines():
                print(line)
    still = [j for j in jogs if not j.moved]
    if still:
        names = ", ".join(joint_name(j.index) for j in still)
        raise DriverError(f"{names} did not move under {torque:g} N m: its direction is not checked")
    return 0


def _ask(answer: Callable[[], str]) -> str:
    try:
        return answer()
    except EOFError:
        raise ValueError("no answer on stdin: give --yes to jog without asking") from None


def _ready(bus: SetupBus, dxl_id: int) -> None:
    """A servo that can take a current: no hardware error latched, in current mode (torque is off)."""
    status = bus.read(dxl_id, ADDR_HARDWARE_ERROR, 1)
    if status:
        raise HardwareFault(
            f"servo {dxl_id} on {bus.port_name}: hardware error 0x{status:02x} ({hardware_error_meaning(status)}):"
            " run `dtxd servo setup` to clear it, then jog again"
        )
    if bus.read(dxl_id, ADDR_OPERATING_MODE, 1) != MODE_CURRENT:
        bus.write(dxl_id, ADDR_OPERATING_MODE, 1, MODE_CURRENT)  # as the driver does at activate


def _jog(
    bus: SetupBus,
    cfg: XM430Config,
    index: int,
    dxl_id: int,
    torque: float,
    seconds: float,
    asked: Callable[[int], bool | None],
) -> Jog:
    reversed_mode = bool(bus.read(dxl_id, ADDR_DRIVE_MODE, 1) & REVERSE_BIT)
    up = _pulse(bus, cfg, dxl_id, torque, seconds)
    seen = asked(index)
    down = _pulse(bus, cfg, dxl_id, -torque, seconds)
    return Jog(index, dxl_id, torque, up, down, seen, reversed_mode)


def _pulse(bus: SetupBus, cfg: XM430Config, dxl_id: int, torque: float, seconds: float) -> float:
    """`torque` N m for `seconds`, then torque off; the signed largest turn from the start (rad)."""
    start = _angle(bus, cfg, dxl_id)
    goal = round(torque / cfg.torque_constant / cfg.current_unit)
    turned = 0.0

    def watch(until: float) -> None:
        nonlocal turned
        while time.monotonic() < until:
            moved = _angle(bus, cfg, dxl_id) - start
            if abs(moved) > abs(turned):
                turned = moved
            time.sleep(0.005)

    try:
        # First: a Bus Watchdog that expired (the daemon's, when it stopped) refuses every goal until cleared.
        bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
        bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
        bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, WATCHDOG)
        bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 1)
        bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, goal)
        watch(time.monotonic() + seconds)
    finally:
        with contextlib.suppress(DriverError):
            bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
        bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)  # raises if it fails: limp_bus tries again
        with contextlib.suppress(DriverError):
            bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
    watch(time.monotonic() + SETTLE)
    return turned


def _angle(bus: SetupBus, cfg: XM430Config, dxl_id: int) -> float:
    return angle_of(cfg, bus.read(dxl_id, ADDR_PRESENT_POSITION, 4, signed=True))
