"""Helpers of the tests on a daemon running in this process: waiting for its ticks and modes, not sleeping for them."""

from __future__ import annotations

from typing import TYPE_CHECKING

from tests.support.loopback import wait_for

if TYPE_CHECKING:
    from dtxd.daemon.service import Daemon

RATE = 15.0  # Hz: the daemon's control rate


def tick(daemon: Daemon) -> int:
    """The number of the daemon's last tick (-1 before the first)."""
    last = daemon.last
    return -1 if last is None else last.tick


def wait_ticks(daemon: Daemon, n: int, seconds: float | None = None) -> bool:
    """Until `daemon` has run `n` ticks more than now (True), or `seconds` pass (False).

    The default timeout is four times their time at 15 Hz and 10 s more: a loaded machine overruns.
    """
    start = tick(daemon)
    return wait_for(lambda: tick(daemon) >= start + n, 4 * n / RATE + 10.0 if seconds is None else seconds)


def wait_mode(daemon: Daemon, mode: str, seconds: float = 10.0) -> bool:
    """Until the daemon's last tick ran in `mode`: its TickRecord says so, and holds that mode's command."""
    return wait_for(lambda: (last := daemon.last) is not None and last.mode == mode, seconds)
