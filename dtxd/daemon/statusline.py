"""The status line of a daemon on a terminal (mode, pattern, hits asked and landed, overruns, compute p99),
and the closing summary every run logs when it ends, on a terminal or not."""

from __future__ import annotations

import asyncio
import collections
import math
import sys
from collections.abc import Callable

import numpy as np

from dtxd.control.task import TickRecord

TOLERANCE = 1  # steps: a hit lands if its onset is within this of a target, as in `dtxd eval`
BIN_MS = 0.1  # ms: the resolution of the whole run's compute times (the summary's p99)
BINS = 10_000  # up to 1 s; a longer one counts in the last bin
MODES = ("starting", "waiting", "run", "safe", "estop", "error")  # the summary's order


class Tally:
    """Targets asked and hits landed within +-1 step, counted tick by tick: a tick listener.

    A hit is settled one tick after its onset, when every target within reach of it is known;
    it takes the nearest unmatched target (the earlier one on a tie), as `dtxd eval` matches.
    """

    def __init__(self) -> None:
        self.asked = self.landed = self.hits = 0
        self._targets: collections.deque[int] = collections.deque()  # unmatched, recent
        self._pending: collections.deque[int] = collections.deque()  # hits not settled yet
        self._next = 0.0  # the target of the coming tick: the first of this tick's horizon
        self._compute: collections.deque[float] = collections.deque(maxlen=450)  # the last 30 s
        self._compute_all = np.zeros(BINS, dtype=np.int64)  # the whole run's, in BIN_MS bins
        self.mode_seconds: dict[str, float] = {}  # s of control in each mode (run, safe, estop, error)
        self._before: tuple[str, float] | None = None  # the last tick's mode and time

    def __call__(self, rec: TickRecord) -> None:
        k = rec.tick
        if self._next > 0:
            self.asked += 1
            self._targets.append(k)
        if rec.hit:
            self.hits += 1
            self._pending.append(k)
        self._next = rec.target[0] if rec.target else 0.0
        if rec.mode == "run":
            self._compute.append(rec.compute_ms)
            self._compute_all[min(BINS - 1, max(0, int(rec.compute_ms / BIN_MS)))] += 1
        if self._before is not None:  # the time from the tick before to this one was the tick before's mode
            mode, t = self._before
            self.mode_seconds[mode] = self.mode_seconds.get(mode, 0.0) + max(0.0, rec.t - t)
        self._before = (rec.mode, rec.t)
        while self._pending and self._pending[0] + TOLERANCE <= k:
            self._settle(self._pending.popleft())
        while self._targets and self._targets[0] < k - 2 * TOLERANCE:
            self._targets.popleft()  # out of reach of any hit still to come

    def _settle(self, hit: int) -> None:
        near = [t for t in self._targets if abs(t - hit) <= TOLERANCE]
        if near:
            self._targets.remove(min(near, key=lambda t: (abs(t - hit), t)))
            self.landed += 1

    @property
    def unrequested(self) -> int:
        """Settled hits that landed near no target."""
        return self.hits - len(self._pending) - self.landed

    @property
    def compute_p99_ms(self) -> float:
        """Of the last 30 s in mode run."""
        return float(np.percentile(self._compute, 99)) if self._compute else float("nan")

    @property
    def compute_p99_run_ms(self) -> float:
        """Of the whole run in mode run, to BIN_MS (the upper edge of its bin)."""
        n = int(self._compute_all.sum())
        if n == 0:
            return float("nan")
        return (int(np.searchsorted(np.cumsum(self._compute_all), math.ceil(0.99 * n))) + 1) * BIN_MS


def line(daemon, tally: Tally) -> str:
    """One status line from the daemon's counters and the tally; a stopped recorder is named at its end."""
    c = daemon.counters
    recorder = getattr(daemon, "recorder", None)
    stopped = f" | RECORDING STOPPED: {recorder.failure}" if recorder is not None and recorder.failure else ""
    return (
        f"dtxd {daemon.robot}: {daemon.mode} | pattern {daemon.pattern.name} | asked {tally.asked}, "
        f"landed {tally.landed} (+-{TOLERANCE} step), unrequested {tally.unrequested} | "
        f"overruns {c.get('overruns', 0)} | compute p99 {tally.compute_p99_ms:.1f} ms{stopped}"
    )


async def report(daemon, tally: Tally, every: float, stop: asyncio.Event, out: Callable[[str], None] | None = None):
    """Write `line` every `every` seconds until `stop` is set."""
    out = out or (lambda text: print(text, file=sys.stderr, flush=True))
    while not stop.is_set():
        try:
            await asyncio.wait_for(stop.wait(), every)
        except TimeoutError:
            if daemon.task is not None:
                out(line(daemon, tally))


def summary(daemon, tally: Tally, why: str) -> str:
    """The closing summary of a run: how long and why it ended, hits, overruns, compute p99 and time in each mode.

    The daemon's own states before control (starting, waiting for the servo bus) come first,
    then the control's modes as the ticks had them.
    """
    c = daemon.counters
    phases = dict(getattr(daemon, "phase_seconds", {}))
    modes = {k: v for k, v in phases.items() if k in ("starting", "waiting")} | tally.mode_seconds
    order = {mode: i for i, mode in enumerate(MODES)}
    ranked = sorted((order.get(m, len(order)), m, s) for m, s in modes.items() if s > 0)
    spent = ", ".join(f"{mode} {seconds:.1f} s" for _, mode, seconds in ranked) or "none"
    p99 = tally.compute_p99_run_ms
    return (
        f"run ended ({why}) after {sum(phases.values()):.1f} s: asked {tally.asked}, landed {tally.landed}"
        f" (+-{TOLERANCE} step), unrequested {tally.unrequested} | overruns {c.get('overruns', 0)}"
        f" | compute p99 {'-' if math.isnan(p99) else f'{p99:.1f} ms'} | time in mode: {spent}"
    )
