"""The daemon's log: every line tagged `[robot mode]`, and each mode change at the level it deserves."""

from __future__ import annotations

import logging

log = logging.getLogger("dtxd")

FORMAT = "%(asctime)s %(levelname)s [%(robot)s %(mode)s] %(name)s: %(message)s"


class ModeFilter(logging.Filter):
    """Adds the robot id and the daemon's mode (read at each record) to every log record."""

    def __init__(self, daemon) -> None:
        super().__init__()
        self.daemon = daemon

    def filter(self, record: logging.LogRecord) -> bool:
        record.robot, record.mode = self.daemon.robot, self.daemon.mode
        return True


def tag_with_mode(daemon) -> None:
    """Make the root logger's handlers write `[robot mode]` on every line."""
    for handler in logging.getLogger().handlers:
        handler.addFilter(ModeFilter(daemon))
        handler.setFormatter(logging.Formatter(FORMAT))


def log_mode(mode: str, reason: str) -> None:
    """A mode change: a warning for the modes that hold zero torque, else info."""
    (log.warning if mode in ("safe", "error", "estop") else log.info)(
        "mode %s%s", mode, f": {reason}" if reason else ""
    )
