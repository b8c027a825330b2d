"""A daemon on an event loop of its own in a thread: how eval, the benchmarks and the tests run it."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dtxd.daemon.service import Daemon


@contextlib.contextmanager
def running_in_thread(daemon: Daemon, start_timeout: float = 120.0) -> Iterator[Daemon]:
    """Run the daemon on an event loop of its own in a thread; yield once it controls, stop on exit."""
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            loop.run_until_complete(daemon.run(stop))
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=serve, name="dtxd-daemon", daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout
    # Safe mode is what the first ticks may see while the sensors catch up after the start.
    while daemon.mode in ("starting", "safe") and not errors and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        if daemon.mode in ("starting", "stopped"):
            if daemon.mode == "stopped":
                thread.join(timeout=10)  # it stops before its thread has the exception that stopped it
            raise RuntimeError(f"the daemon did not start: {errors[0] if errors else daemon.mode}")
        yield daemon
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=30)
    if errors:
        raise errors[0]
