"""The daemon's log: every line tagged `[robot mode]`, each mode change at the level it deserves,
and a throttle that keeps a flood of commands to a line a second (journald drops lines past its
own rate limit, and they would be the important ones)."""

from __future__ import annotations

import asyncio
import logging
import math
import os
import sys
import threading
import time
import traceback

log = logging.getLogger("dtxd")
LOG_EVERY = 1.0  # s: at most one log line per key and kind of event in this long
LEVELS = ("debug", "info", "warning", "error")  # --log-level and [daemon] log_level
SYSLOG = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6}  # else 7, debug


def under_journal() -> bool:
    """Whether stderr is the journal's stream: systemd sets JOURNAL_STREAM to its device:inode."""
    try:
        dev, ino = (int(x) for x in os.environ.get("JOURNAL_STREAM", "").split(":"))
        st = os.fstat(sys.stderr.fileno())
    except (ValueError, OSError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def priority(levelno: int) -> int:
    """The syslog priority of a logging level: 2 critical, 3 error, 4 warning, 6 info, 7 debug."""
    return next((p for level, p in sorted(SYSLOG.items(), reverse=True) if levelno >= level), 7)


def prefixed(text: str, priority: int) -> str:
    """Every line of `text` with `<priority>` first: journald reads a stream line by line, and a line
    without its own prefix is stored at info (a traceback's lines under an error's first one)."""
    return "\n".join(f"<{priority}>{line}" for line in text.split("\n"))


def say(text: str, priority: int = 3) -> None:
    """Write `text` on stderr as the process's own line (the CLI's fatal `dtxd: error: ...`), with its
    priority under the journal (default 3, err), as is off it."""
    print(prefixed(text, priority) if under_journal() else text, file=sys.stderr, flush=True)


class JournalFormatter(logging.Formatter):
    """`<N>` first on every line, the syslog priority that journald reads off it (sd-daemon(3)); no time:
    journald stamps it. A record of several lines (a traceback) keeps its priority on each of them."""

    def format(self, record: logging.LogRecord) -> str:
        return prefixed(super().format(record), priority(record.levelno))


def formatter(tagged: bool = False) -> logging.Formatter:
    """One line per record: with its priority under systemd (on each line of a traceback), else with a time and
    level (`tagged`: [robot mode])."""
    body = ("[%(robot)s %(mode)s] " if tagged else "") + "%(name)s: %(message)s"
    if under_journal():
        return JournalFormatter(body)
    return logging.Formatter("%(asctime)s %(levelname)s " + body)


class _Stderr(logging.StreamHandler):
    """A handler on whatever sys.stderr is at each record: one kept from the start may be closed since
    (pytest swaps stderr per test; a daemon thread logs on after the test that started it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        """Always sys.stderr: what StreamHandler.__init__ sets is not kept."""


def setup(level: str = "info") -> None:
    """The process's logging: one handler on stderr at `level` (one of LEVELS).

    Under the journal, what Python itself writes on stderr gets a priority too: an uncaught
    exception's traceback (in the main thread or another) and an exception it ignores are err
    on every line, a warning from the `warnings` module goes through logging at warning.
    """
    handler = _Stderr()
    handler.setFormatter(formatter())
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    if under_journal():
        sys.excepthook = _journal_excepthook
        threading.excepthook = _journal_thread_excepthook
        sys.unraisablehook = _journal_unraisablehook
        logging.captureWarnings(True)


def _journal_excepthook(kind, value, tb) -> None:
    """sys.excepthook under the journal: the traceback, each line at err."""
    say(_traceback(kind, value, tb))


def _traceback(kind, value, tb) -> str:
    return "".join(traceback.format_exception(kind, value, tb)).rstrip("\n")


def _journal_thread_excepthook(args: threading.ExceptHookArgs) -> None:
    """threading.excepthook under the journal: as Python writes it, each line at err."""
    if args.exc_type is SystemExit:
        return
    name = args.thread.name if args.thread is not None else threading.get_ident()
    say(f"Exception in thread {name}:\n{_traceback(args.exc_type, args.exc_value, args.exc_traceback)}")


def _journal_unraisablehook(unraisable) -> None:
    """sys.unraisablehook under the journal ("Exception ignored in ..."), each line at err."""
    what = unraisable.err_msg or "Exception ignored in"
    if unraisable.object is not None:
        what = f"{what}: {unraisable.object!r}"
    say(f"{what}\n{_traceback(unraisable.exc_type, unraisable.exc_value, unraisable.exc_traceback)}")


def set_level(level: str) -> None:
    logging.getLogger().setLevel(level.upper())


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
        handler.setFormatter(formatter(tagged=True))


def log_mode(mode: str, reason: str) -> None:
    """A mode change: a warning for the modes that hold zero torque, else info."""
    (log.warning if mode in ("safe", "error", "estop") else log.info)(
        "mode %s%s", mode, f": {reason}" if reason else ""
    )


class Throttle:
    """At most one log line per key and `every` s: the caller logs the first; the rest are counted
    and summed up in one line when that time is over ("dropped 4,999 more bad puts on ...").

    The summary's `{last}` is the last message held back: for a flood of e-stop toggles, the
    state it ended in. Its calls run on the event loop (`loop` times the summaries).
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        summary: str,
        every: float = LOG_EVERY,
        logger: logging.Logger | None = None,
        level: int = logging.WARNING,
    ) -> None:
        self._loop, self._summary, self._every = loop, summary, every
        self._log, self._level = logger or log, level
        self._last: dict[str, float] = {}  # key -> when its last line was logged
        self._held: dict[str, list] = {}  # key -> [count, the last message, since, timer]

    def allow(self, key: str, message: str) -> bool:
        """True: log this one now. False: it was counted, for the summary line."""
        now = time.monotonic()
        held = self._held.get(key)
        if held is None and now - self._last.get(key, -math.inf) >= self._every:
            self._last[key] = now
            return True
        if held is None:
            timer = self._loop.call_later(self._last[key] + self._every - now, self.flush, key)
            held = self._held[key] = [0, "", self._last[key], timer]
        held[0] += 1
        held[1] = message if len(message) <= 200 else message[:200] + "..."
        return False

    def flush(self, key: str | None = None) -> None:
        """Log the summary of `key` (or of every key) now."""
        for k in [key] if key is not None else list(self._held):
            if k not in self._held:
                continue
            count, message, since, timer = self._held.pop(k)
            timer.cancel()
            now = self._last[k] = time.monotonic()
            self._log.log(self._level, self._summary.format(n=count, key=k, s=now - since, last=message))
