"""`dtxd servo range`: the joints' range, moved by hand with torque off, as the soft limits in the config.

With every servo's torque off (`dtxd.bringup.limp_bus`) the builder moves each joint by hand
to both of its limits. The command samples Present Position until Enter (or for `--seconds`),
then writes `[babble] theta_min` / `theta_max` (the soft limits of the babbling and of the
daemon's safety layer, `dtxd.control.safety.SafetyConfig.of`) with `margin` rad inside what it
saw, keeping the rest of the config file. It refuses, writing nothing, a joint that moved
through less than `MIN_SPAN`, a range that does not hold the zero pose (0 rad), and one that
reaches outside the physical range the daemon allows (`SafetyConfig.physical_min/max`).
"""

from __future__ import annotations

import select
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tomlkit

from dtxd.bringup import angle_of, joint_name, limp_bus, store_keys
from dtxd.config import Config
from dtxd.control.safety import SafetyConfig
from dtxd.drivers.xm430_table import ADDR_PRESENT_POSITION
from dtxd.dtxnet.config import soft_limits_problem

MARGIN = 0.1  # rad kept inside each limit seen (--margin)
MAX_MARGIN = 0.5  # rad: a larger --margin is refused
MIN_SPAN = 0.5  # rad a joint must have moved through, limits to limits, margins left in
SAMPLE_PERIOD = 0.01  # s between reads of every servo's Present Position
SHOW_PERIOD = 0.25  # s between live lines on a terminal


@dataclass(frozen=True)
class JointRange:
    """What one joint went through by hand (rad) and the soft limits from it."""

    index: int
    dxl_id: int
    low: float
    high: float
    margin: float

    @property
    def limits(self) -> tuple[float, float]:
        return round(self.low + self.margin, 3), round(self.high - self.margin, 3)

    def line(self) -> str:
        lo, hi = self.limits
        return (
            f"{joint_name(self.index)}, servo {self.dxl_id}: {self.low:+.3f} .. {self.high:+.3f} rad by hand"
            f" -> theta_min {lo:+.3f}, theta_max {hi:+.3f}"
        )


def range_command(cfg: Config, path: Path | None, margin: float = MARGIN, seconds: float | None = None) -> int:
    """`dtxd servo range`: sample the joints moved by hand, then write the soft limits into `path`."""
    if path is None:
        raise ValueError("give --config FILE: the joint range is stored in a config file")
    if not 0 <= margin <= MAX_MARGIN:  # also refuses nan
        raise ValueError(f"--margin must be 0..{MAX_MARGIN:g} rad, got {margin}")
    if seconds is not None and not 0 < seconds <= 3600:
        raise ValueError(f"--seconds must be in (0, 3600], got {seconds}")
    xm = cfg.xm430
    until = f"for {seconds:g} s" if seconds is not None else "until Enter"
    print(
        f"torque off on servos {', '.join(map(str, xm.ids))} ({xm.port}): move each joint by hand to both of its"
        f" limits, slowly; sampling {until} ...",
        file=sys.stderr,
    )
    low, high = sample(cfg, seconds)
    seen = zip(xm.ids, low, high, strict=True)
    ranges = [JointRange(i, dxl_id, lo, hi, margin) for i, (dxl_id, lo, hi) in enumerate(seen)]
    check(ranges)
    for r in ranges:
        print(r.line())
    theta_min = [r.limits[0] for r in ranges]
    theta_max = [r.limits[1] for r in ranges]
    values = f"theta_min = {theta_min}, theta_max = {theta_max} were not stored"
    keys = {"theta_min": tomlkit.array(theta_min), "theta_max": tomlkit.array(theta_max)}
    store_keys(Path(path), "babble", keys, values)
    print(f"theta_min = {theta_min}, theta_max = {theta_max} (margin {margin:g} rad) -> [babble] of {path}")
    if not cfg.planner.ready_pose:
        before = [(a + b) / 2 for a, b in zip(cfg.babble.theta_min, cfg.babble.theta_max, strict=False)]
        after = [(a + b) / 2 for a, b in zip(theta_min, theta_max, strict=True)]
        print(
            f"note: the daemon's ready pose is the middle of these limits ([planner] ready_pose = []):"
            f" [{_angles(before)}] -> [{_angles(after)}] rad; set [planner] ready_pose to keep the old one",
            file=sys.stderr,
        )
    return 0


def _angles(values: list[float]) -> str:
    return ", ".join(f"{v:+.2f}" for v in values)


def sample(cfg: Config, seconds: float | None) -> tuple[list[float], list[float]]:
    """The lowest and highest angle of every joint (rad) while torque is off, until Enter or `seconds`."""
    xm = cfg.xm430
    low, high = [float("inf")] * len(xm.ids), [float("-inf")] * len(xm.ids)
    live = sys.stderr.isatty()
    with limp_bus(xm) as bus:
        start = shown = time.monotonic()
        while True:
            for k, dxl_id in enumerate(xm.ids):
                a = angle_of(xm, bus.read(dxl_id, ADDR_PRESENT_POSITION, 4, signed=True))
                low[k], high[k] = min(low[k], a), max(high[k], a)
            now = time.monotonic()
            if live and now - shown >= SHOW_PERIOD:
                shown = now
                now_seen = enumerate(zip(low, high, strict=True))
                line = "   ".join(f"{joint_name(k)} {lo:+.2f} .. {hi:+.2f}" for k, (lo, hi) in now_seen)
                print(f"\r{line} rad ", end="", file=sys.stderr, flush=True)
            if seconds is not None and now - start >= seconds:
                break
            if seconds is None and _entered(SAMPLE_PERIOD):
                break
            if seconds is not None:
                time.sleep(SAMPLE_PERIOD)
    if live:
        print(file=sys.stderr)
    return low, high


def _entered(wait: float) -> bool:
    """Whether a line (or the end) came on stdin within `wait` s."""
    ready, _, _ = select.select([sys.stdin], [], [], wait)
    if ready:
        sys.stdin.readline()
    return bool(ready)


def check(ranges: list[JointRange]) -> None:
    """ValueError naming the first joint whose range cannot be soft limits; nothing is written then."""
    safety = SafetyConfig()
    for r in ranges:
        name = f"{joint_name(r.index)} (servo {r.dxl_id})"
        span = r.high - r.low
        if span - 2 * r.margin < MIN_SPAN:
            raise ValueError(
                f"{name} moved through {span:.3f} rad only ({r.low:+.3f} .. {r.high:+.3f}), less than"
                f" {MIN_SPAN:g} rad with the {r.margin:g} rad margins: move every joint to both of its limits"
                " while it samples; nothing written"
            )
        if not r.low < 0 < r.high:
            raise ValueError(
                f"{name} went through {r.low:+.3f} .. {r.high:+.3f} rad, which does not hold its zero pose (0 rad):"
                " run `dtxd servo zero` with the arm at its zero pose first; nothing written"
            )
        if r.index < len(safety.physical_min):
            lo, hi = safety.physical_min[r.index], safety.physical_max[r.index]
            if r.low < lo or r.high > hi:
                raise ValueError(
                    f"{name} reached {r.low:+.3f} .. {r.high:+.3f} rad, outside the physical range the daemon"
                    f" allows ({lo:+g} .. {hi:+g} rad, where it stops the arm): check the zero pose"
                    " (`dtxd servo zero`); nothing written"
                )
    # What would be written must also load: the daemon refuses soft limits within SOFT_MARGIN of the stops.
    lows, highs = tuple(r.low + r.margin for r in ranges), tuple(r.high - r.margin for r in ranges)
    problem = soft_limits_problem(lows, highs, "babble")
    if problem:
        raise ValueError(f"{problem}; a larger --margin keeps them inside; nothing written")
