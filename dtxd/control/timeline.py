"""The target timeline: the hits asked for, and the paper's target generators.

A target is a hit of volume o_target (the task state, 0..2) at a time on the host monotonic
clock. The control task asks for the horizon: the target of each of the next T_control ticks,
0 where no hit is asked. A hit belongs to the tick nearest to its time.
"""

from __future__ import annotations

import bisect
import threading

import numpy as np

from dtxd.wire import MAX_VOLUME, Target

MAX_PENDING = 10_000  # hits a client may have scheduled at once: a flood cannot exhaust memory


class TimelineFull(ValueError):
    """A batch of hits that does not fit in the schedule; none of it was scheduled."""


class Timeline:
    """Scheduled hits, thread-safe, in time order.

    Two lists: the hits clients asked for, capped at MAX_PENDING, and the built-in pattern's,
    which are not capped (the pattern adds at most one a tick, forgotten a second after its
    time), so the pattern is never refused however full the clients made the schedule.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._asked: list[Target] = []
        self._generated: list[Target] = []

    def schedule(self, targets: list[Target]) -> None:
        """Schedule a client's batch of hits, all or nothing; TimelineFull when it does not fit."""
        with self._lock:
            free = MAX_PENDING - len(self._asked)
            if len(targets) > free:
                raise TimelineFull(
                    f"the schedule is full: {len(self._asked)} hits pending, room for {free}, "
                    f"{len(targets)} asked; nothing of this command was scheduled "
                    "(cmd/clear, `dtxd target --clear`, removes what is pending)"
                )
            for t in targets:
                bisect.insort(self._asked, t)

    def add_generated(self, target: Target) -> None:
        """Schedule a hit of the built-in pattern: never refused."""
        with self._lock:
            bisect.insort(self._generated, target)

    def clear(self) -> None:
        with self._lock:
            self._asked.clear()
            self._generated.clear()

    def clear_asked(self, after: float, sender: str | None = None) -> int:
        """Remove the clients' hits at or after `after` (only `sender`'s if given); the pattern's stay.

        How many went. Those before `after` are history, forgotten a second after their time.
        """
        with self._lock:
            i = _first(self._asked, after)
            future = self._asked[i:]
            kept = [] if sender is None else [t for t in future if t.sender != sender]
            self._asked = self._asked[:i] + kept  # still in time order
            return len(future) - len(kept)

    def pending(self, after: float) -> list[Target]:
        """Hits at or after `after`, in time order."""
        with self._lock:
            return sorted(t for ts in (self._asked, self._generated) for t in ts[_first(ts, after) :])

    def count_pending(self, after: float) -> int:
        """len(pending(after)) without the list: the status document asks for it at every query."""
        with self._lock:
            return sum(len(ts) - _first(ts, after) for ts in (self._asked, self._generated))

    def horizon(self, now: float, period: float, steps: int) -> np.ndarray:
        """o_target for the ticks now + i * period, i = 1..steps (0 where nothing is asked)."""
        out = np.zeros(steps)
        lo, hi = now + 0.5 * period, now + (steps + 0.5) * period
        with self._lock:
            for ts in (self._asked, self._generated):
                for t in ts[_first(ts, lo) :]:
                    if t.time >= hi:
                        break
                    k = round((t.time - now) / period) - 1
                    out[k] = max(out[k], t.volume)
        return out

    def forget_before(self, t: float) -> None:
        """Drop hits older than t (they are history)."""
        with self._lock:
            for ts in (self._asked, self._generated):
                del ts[: _first(ts, t)]


def _first(targets: list[Target], t: float) -> int:
    """Index of the first target at or after time t."""
    return bisect.bisect_left(targets, Target(t, -np.inf))


def next_horizon(timeline: Timeline, pattern: Pattern, k: int, t: float, period: float, steps: int) -> np.ndarray:
    """Tick k at time t: add the pattern's hit `steps` ahead (as the paper decides it), then the horizon."""
    ahead = pattern.next(k + steps)
    if ahead > 0:
        timeline.add_generated(Target(t + steps * period, ahead))
    timeline.forget_before(t - 1.0)
    return timeline.horizon(t, period, steps)


class Pattern:
    """A built-in target generator, asked once per tick for the tick T_control steps ahead."""

    name = "off"

    def next(self, step: int) -> float:
        """The target of control step `step` (0: no hit)."""
        return 0.0


class Constant(Pattern):
    """The paper's Constant Target Generation: o_target = 1 every 2 s."""

    name = "constant"

    def __init__(self, rate: float = 15.0, every: float = 2.0, volume: float = 1.0) -> None:
        self.every_steps = max(1, round(every * rate))
        self.volume = volume

    def next(self, step: int) -> float:
        return self.volume if step % self.every_steps == 0 else 0.0


class Random(Pattern):
    """The paper's Random Target Generation: each step, with 10 % probability, U[0, 2]."""

    name = "random"

    def __init__(self, seed: int = 0, probability: float = 0.1, high: float = MAX_VOLUME) -> None:
        self._rng = np.random.default_rng(seed)
        self.probability = probability
        self.high = high

    def next(self, step: int) -> float:
        hit = self._rng.random() < self.probability
        volume = self._rng.uniform(0.0, self.high)
        return float(volume) if hit else 0.0


def make_pattern(name: str, rate: float, seed: int = 0) -> Pattern:
    """The generator called `name`: constant, random or off."""
    patterns = {"constant": lambda: Constant(rate), "random": lambda: Random(seed), "off": Pattern}
    if name not in patterns:
        raise ValueError(f"pattern must be one of {', '.join(patterns)}, got {name!r}")
    return patterns[name]()
