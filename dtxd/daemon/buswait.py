"""The daemon's wait for the servo bus at start: a robot whose servo supply comes up late never fails.

On a robot the daemon may start before its servos can answer: the U2D2 not enumerated yet, or
enumerated with the 12 V servo supply still off. Either way the start would end with exit 69,
and systemd's start limit (5 tries in 2 minutes) would leave the unit `failed` for good. So
before it opens the devices, `dtxd run` (not `--sim`, whose twin is always there) probes the
bus every RETRY s: the port opens and every configured servo answers a ping. Until then it is
in mode `waiting`, with the reason, in the status queryable and on systemd's status line
(STATUS=), and it logs a line when it starts waiting, when the reason changes and every
REPEAT s. `[daemon] bus_wait` s > 0 bounds the wait (then DeviceNotFound, exit 69); 0 waits
as long as it takes.

What a wait cannot fix is not waited for: a servo of another model, or a hardware error, is
left to the drivers' own configure, which refuses it (exit 69).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable

from dtxd.drivers.base import DeviceNotFound, DriverError
from dtxd.drivers.xm430 import XM430Config
from dtxd.drivers.xm430_bus import XM430Bus

log = logging.getLogger("dtxd")
RETRY = 2.0  # s between probes
REPEAT = 30.0  # s between the "still waiting" lines while the reason stays the same
KEEPALIVE = 0.5  # s between WATCHDOG=1 pings while the daemon waits or starts (the unit's WatchdogSec=2)
START_LIMIT = 120.0  # s of pings after the wait, while the devices open (the unit's TimeoutStartSec)


def probe(cfg: XM430Config) -> str:
    """'' when the servo port opens and every servo in `cfg.ids` answers a ping; else why not.

    The port is closed again: the driver opens it for good. Blocks (up to a ping's timeouts).
    """
    bus = XM430Bus(cfg.port, cfg.baudrate, cfg.ids, cfg.retries)
    try:
        bus.open()
    except DeviceNotFound as exc:  # absent, not permitted (yet: udev sets the mode), held by another program
        return str(exc)
    try:
        silent = [i for i in cfg.ids if bus.ping(i) is None]
    except DriverError as exc:  # the port itself failed under the ping (an adapter going away)
        return f"servo port {cfg.port}: {exc}"
    finally:
        bus.close()
    if silent:
        which = "servo" if len(silent) == 1 else "servos"
        return (
            f"no answer from {which} {', '.join(map(str, silent))} on {cfg.port} at {cfg.baudrate} bit/s"
            " (servo supply off? `dtxd scan` lists what answers)"
        )
    return ""


def _duration(seconds: float) -> str:
    minutes, s = divmod(round(seconds), 60)
    return f"{minutes} min {s} s" if minutes else f"{s} s"


async def wait_for_bus(
    cfg: XM430Config,
    limit: float,
    stop: asyncio.Event,
    on_wait: Callable[[str], None],
    retry: float = RETRY,
    repeat: float = REPEAT,
) -> float:
    """Probe until the bus answers (returns the seconds waited) or `stop` is set (idem, with `stop` set).

    `on_wait(reason)` is called at the first failed probe and whenever the reason changes (the
    daemon's mode `waiting`). With `limit` > 0, DeviceNotFound after that many seconds of waiting.
    """
    loop = asyncio.get_running_loop()
    started = time.monotonic()
    said, said_at = "", 0.0
    while True:
        probed = time.monotonic()
        reason = await loop.run_in_executor(None, probe, cfg)
        now = time.monotonic()
        waited = now - started
        if not reason:
            if said:
                log.info("servo bus on %s answers after %s of waiting", cfg.port, _duration(waited))
            return waited
        if limit and waited >= limit:
            raise DeviceNotFound(f"{reason}; gave up after {_duration(waited)} ([daemon] bus_wait = {limit:g})")
        if reason != said:
            on_wait(reason)  # first: the line below is tagged with the mode it sets
            limit_text = f"up to {_duration(limit)}" if limit else "until it answers"
            log.warning("waiting for the servo bus (%s, every %g s): %s", limit_text, retry, reason)
            said, said_at = reason, now
        elif now - said_at >= repeat:
            log.info("still waiting for the servo bus after %s: %s", _duration(waited), reason)
            said_at = now
        try:
            await asyncio.wait_for(stop.wait(), max(0.0, retry - (time.monotonic() - probed)))
        except TimeoutError:
            continue
        return time.monotonic() - started


class Keepalive:
    """WATCHDOG=1 every `every` s from a thread of its own, while the daemon waits for the bus and then starts.

    Waiting, the daemon has told systemd READY=1 (a start job that never ends would hold up
    the boot's multi-user.target), so the unit's WatchdogSec holds from then on, and nothing
    ticks yet to ping it. A thread, not the event loop: opening the devices blocks the loop.
    `limit(s)` ends the pings s from now (a start that hangs is then killed by the watchdog, as
    TimeoutStartSec would have), `close()` at once: the control loop pings from its first tick.
    """

    def __init__(self, notify: Callable[[str], object], every: float = KEEPALIVE) -> None:
        self._notify, self._every = notify, every
        self._until = float("inf")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="watchdog-keepalive", daemon=True)
            self._thread.start()

    def limit(self, seconds: float) -> None:
        self._until = time.monotonic() + seconds

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set() and time.monotonic() < self._until:
            self._notify("WATCHDOG=1")
            self._stop.wait(self._every)
