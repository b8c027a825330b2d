"""Time across machines: the daemon's wall clock, and each sender's offset from it, NTP-style.

Targets carry absolute times ("at", UNIX s) on the sender's clock. Before it schedules, a
sender (`dtxd play`) declares a queryable `dtxd/clock/<sender>` that answers its wall time and
asks the daemon `cmd/sync` with its id. The daemon then queries that clock a few times, keeps
the exchange with the smallest round trip, and from then on maps the sender's "at" times onto
its own clock with that offset (`wire.parse_target`'s `offset`). The queries run on the event
loop with short timeouts, never in the control thread; several syncs at once are bounded.

The twin's injected offset (`dtxd run --sim --clock-offset S`) shifts the daemon's wall clock
(`Wall`) by S wherever the daemon reads it for commands and telemetry, so that one machine can
test two arms whose clocks disagree.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from dtxd.wire import CommandError, clock_offset, dumps, parse_clock, parse_sync

EXCHANGES = 8  # queries of the sender's clock per sync
TIMEOUT = 0.5  # s a query may take; a clock that does not answer in it ends the sync
MAX_SENDERS = 256  # offsets kept, the oldest forgotten first
MAX_SYNCS = 4  # syncs running at once; more are refused ("busy")
MAX_INJECTED = 3600.0  # s: the twin's injected offset, either way


class Wall:
    """The daemon's wall clock, UNIX s: time.time(), plus the twin's injected offset."""

    def __init__(self, injected: float = 0.0) -> None:
        if not (abs(injected) <= MAX_INJECTED):  # also refuses nan
            raise ValueError(f"--clock-offset must be a number of seconds within +-{MAX_INJECTED:.0f}, got {injected}")
        self.injected = float(injected)

    def __call__(self) -> float:
        return time.time() + self.injected


@dataclass(frozen=True)
class Offset:
    """One sender's clock: the daemon's wall time minus the sender's, and how far it can be wrong."""

    offset: float  # s
    uncertainty: float  # s: half the smallest round trip
    measured: float  # host monotonic s of the sync
    exchanges: int  # queries answered

    def as_dict(self, now: float) -> dict:
        return {"offset": self.offset, "uncertainty": self.uncertainty, "age": now - self.measured}


# A query of a clock: (key, payload, timeout) -> (our time sent, reply payload, our time received), or None.
Ask = Callable[[str, bytes, float], Awaitable[tuple[float, bytes, float] | None]]


class Clocks:
    """The senders' offsets, kept per sender id, and the `cmd/sync` that measures one."""

    def __init__(self, wall: Wall, ask: Ask, exchanges: int = EXCHANGES, timeout: float = TIMEOUT) -> None:
        self.wall, self._ask = wall, ask
        self.exchanges, self.timeout = exchanges, timeout
        self._offsets: collections.OrderedDict[str, Offset] = collections.OrderedDict()
        self._running = 0
        self._reference = ("", 0.0)  # the last synced sender and its offset: the ticks' reference

    def offset(self, sender: str) -> float:
        """The daemon's clock minus `sender`'s: 0 for a sender never synced (its clock taken as ours)."""
        known = self._offsets.get(sender) if sender else None
        return known.offset if known is not None else 0.0

    async def sync(self, payload: bytes) -> dict:
        """cmd/sync (on the loop): measure the sender's clock, keep its offset, reply it."""
        sender = parse_sync(payload)
        if self._running >= MAX_SYNCS:
            raise CommandError(f"busy: {MAX_SYNCS} clock syncs running; ask again")
        self._running += 1
        try:
            measured = await self.measure(sender)
        finally:
            self._running -= 1
        self._offsets[sender] = measured
        self._reference = (sender, measured.offset)
        self._offsets.move_to_end(sender)
        while len(self._offsets) > MAX_SENDERS:
            self._offsets.popitem(last=False)
        return {
            "sender": sender,
            "offset": measured.offset,
            "uncertainty": measured.uncertainty,
            "exchanges": measured.exchanges,
            "time": self.wall(),
        }

    async def measure(self, sender: str) -> Offset:
        """`exchanges` queries of dtxd/clock/<sender>, one after another; CommandError if it does not answer."""
        key, payload = f"dtxd/clock/{sender}", dumps({}).encode()
        got: list[tuple[float, float, float]] = []
        for _ in range(self.exchanges):
            answer = await self._ask(key, payload, self.timeout)
            if answer is None:
                break
            t0, reply, t1 = answer
            try:
                got.append((t0, parse_clock(reply), t1))
            except CommandError as exc:
                raise CommandError(f"{key} answered no time: {exc}") from None
        if not got:
            raise CommandError(f"no reply from {key} within {self.timeout:g} s: the sender must answer its clock there")
        offset, uncertainty = clock_offset(got)
        return Offset(offset, uncertainty, time.monotonic(), len(got))

    def reference(self) -> float:
        """The time on the clock the control ticks lock to: the last synced sender's, this daemon's before any."""
        return self.wall() - self._reference[1]  # one tuple, set on the loop: safe to read from the control thread

    def status(self) -> dict:
        """The status document's "clock": the injected offset and each sender's offset, uncertainty and age."""
        now = time.monotonic()
        return {
            "injected_offset": self.wall.injected,
            "reference": self._reference[0],  # whose clock the ticks lock to ('' for this daemon's)
            "senders": {s: o.as_dict(now) for s, o in self._offsets.items()},
        }
