"""The signals that stop the daemon: every one Python can catch goes through the clean stop.

The clean stop ends control, switches the servos' torque off and closes the devices, then the
process exits.
- SIGTERM (systemd's stop), SIGINT (Ctrl-C) and SIGHUP (a closed terminal, or `kill -HUP`):
  the clean stop, exit 0. SIGHUP does not reload: the config, the model and the e-stop file are
  read at start, and nothing of them can be swapped safely under a running arm; restart instead.
- The other signals whose default action ends the process (SIGQUIT, SIGUSR1, SIGUSR2, SIGALRM,
  ...): the same stop, then exit 128 + the signal's number, as death by it would give, so that
  systemd (Restart=on-failure) and scripts see a failure.
- SIGKILL cannot be caught, and SIGSEGV, SIGBUS, SIGILL, SIGFPE and SIGABRT are faults of the
  process itself, where no Python can run safely: the servos' Bus Watchdog stops the arm then.
"""

from __future__ import annotations

import asyncio
import logging
import signal

log = logging.getLogger(__name__)

CLEAN = ("SIGTERM", "SIGINT", "SIGHUP")
# Default action: terminate (or core). SIGPIPE and SIGXFSZ are left as Python sets them
# (ignored: a broken pipe or a too-large file is an OSError where it happens).
FATAL = ("SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGVTALRM", "SIGPROF", "SIGXCPU", "SIGPWR", "SIGSTKFLT", "SIGIO")


def _present(names: tuple[str, ...]) -> list[signal.Signals]:
    return [getattr(signal, n) for n in names if hasattr(signal, n)]  # SIGPWR, SIGSTKFLT: Linux only


class StopSignals:
    """Sets the daemon's stop event on any of the signals above; `exit_code` is what the process returns."""

    def __init__(self) -> None:
        self.caught: signal.Signals | None = None

    def install(self, loop: asyncio.AbstractEventLoop, stop: asyncio.Event) -> None:
        """Handle them on the event loop (loop.add_signal_handler: the handler runs as a loop callback)."""
        for sig in _present(CLEAN) + _present(FATAL):
            loop.add_signal_handler(sig, self._caught, sig, stop)

    def _caught(self, sig: signal.Signals, stop: asyncio.Event) -> None:
        if self.caught is None or self.caught.name in CLEAN:  # a fatal one, once caught, sets the exit code
            self.caught = sig
        # A clean stop is what systemctl stop and Ctrl-C ask for: info. The others end as a failure: warning.
        log.log(logging.INFO if sig.name in CLEAN else logging.WARNING, "%s: stopping, torque off", sig.name)
        stop.set()

    @property
    def exit_code(self) -> int:
        """0 after a clean stop (or none), 128 + the number of a fatal signal caught."""
        if self.caught is None or self.caught.name in CLEAN:
            return 0
        return 128 + int(self.caught)
