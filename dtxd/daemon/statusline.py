"""The status line of a daemon on a terminal: mode, pattern, hits asked and landed, overruns, compute p99."""

from __future__ import annotations

import asyncio
import collections
import sys
from collections.abc import Callable

import numpy as np

from dtxd.control.task import TickRecord

TOLERANCE = 1  # steps: a hit lands if its onset is within this of a target, as in `dtxd eval`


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
        return float(np.percentile(self._compute, 99)) if self._compute else float("nan")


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
