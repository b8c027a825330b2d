"""The Zenoh bridge: telemetry out, drum targets and commands in, on dtxd/<robot>/...

Keys (payloads are strict JSON with "v": 1, documented in the README):
    state, control, event/hit, error       published
    view/camera, view/dtxnet               published for `dtxd view` (low priority, dropped under congestion)
    status                                 queryable
    cmd/target, cmd/pattern, cmd/estop     subscriber (put) and queryable (get, with a reply)
    alive                                  liveliness token

Zenoh calls its callbacks on its own threads; they only hand the sample or query to the
asyncio loop, which validates, acts and replies. A bad command never raises out of here, and
a flood of them is logged as one line per key and second, with a count of the rest.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

import zenoh

from dtxd.config import ZenohConfig
from dtxd.transport import BridgeError, one_line, session_config
from dtxd.wire import CommandError, dumps

log = logging.getLogger(__name__)
COMMANDS = ("cmd/target", "cmd/pattern", "cmd/estop")
TELEMETRY = ("state", "control", "event/hit", "error")
VIEW = {"view/camera": zenoh.Encoding.IMAGE_JPEG, "view/dtxnet": zenoh.Encoding.APPLICATION_JSON}
LOG_EVERY = 1.0  # s: at most one log line per key and kind of trouble in this long


class _Throttle:
    """At most one log line per key and `every` s: the caller logs the first; the rest are counted
    and summed up in one line when that time is over ("dropped 4,999 more bad puts on ...")."""

    def __init__(self, loop: asyncio.AbstractEventLoop, summary: str, every: float = LOG_EVERY) -> None:
        self._loop, self._summary, self._every = loop, summary, every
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
            log.warning(self._summary.format(n=count, key=k, s=now - since, last=message))


class Bridge:
    """One Zenoh session and every key of one robot."""

    def __init__(
        self,
        cfg: ZenohConfig,
        robot: str,
        loop: asyncio.AbstractEventLoop,
        handlers: dict[str, Callable[[bytes], dict]],
        status: Callable[[], dict],
    ) -> None:
        self.prefix = f"dtxd/{robot}"
        self._cfg, self._loop, self._handlers, self._status = cfg, loop, handlers, status
        self._session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list[object] = []
        self._subscribed: dict[str, bool] = {}  # view key -> anyone subscribes (Zenoh tells us when it changes)
        self.rejected = 0  # bad commands, by put or get
        self.accepted = 0
        in_the_last = "in the last {s:.1f} s (the last: {last})"
        self._bad_puts = _Throttle(loop, "dropped {n:,} more bad puts on {key} " + in_the_last)
        self._failures = _Throttle(loop, "{n:,} more commands on {key} failed " + in_the_last)
        self._zenoh_errors = _Throttle(loop, "{n:,} more Zenoh calls for {key} failed " + in_the_last)
        self._traced: set[tuple[str, str]] = set()  # (key, exception type): its traceback is logged once

    def open(self) -> None:
        """Open the session and declare every key; BridgeError (one line) if that cannot be done."""
        try:
            s = self._session = zenoh.open(session_config(self._cfg))
            for name in TELEMETRY:
                key = f"{self.prefix}/{name}"
                self._pubs[name] = s.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
            for name, encoding in VIEW.items():  # frames yield to telemetry and commands on a slow link
                key = f"{self.prefix}/{name}"
                low, drop = zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP
                pub = self._pubs[name] = s.declare_publisher(
                    key, encoding=encoding, priority=low, congestion_control=drop
                )
                self._decls.append(pub.declare_matching_listener(self._matching_changed(name)))
            for name in COMMANDS:
                key = f"{self.prefix}/{name}"
                self._decls.append(s.declare_subscriber(key, self._from_zenoh(name, query=False)))
                self._decls.append(s.declare_queryable(key, self._from_zenoh(name, query=True), complete=True))
            status = self._from_zenoh("status", query=True)
            self._decls.append(s.declare_queryable(f"{self.prefix}/status", status, complete=True))
            self._decls.append(s.liveliness().declare_token(f"{self.prefix}/alive"))
        except zenoh.ZError as exc:
            self.close()
            raise BridgeError(self._open_error(exc)) from None
        log.info("zenoh: %s on %s", self._cfg.mode, ", ".join(self._cfg.listen) or "-")

    def _open_error(self, exc: zenoh.ZError) -> str:
        text = str(exc)
        where = [e for e in (*self._cfg.listen, *self._cfg.connect) if e in text]
        endpoints = ", ".join(where or self._cfg.listen or self._cfg.connect) or "-"
        if "in use" in text or "os error 98" in text:
            return f"{endpoints} is in use: is another dtxd running?"
        return f"cannot open the Zenoh session ({self._cfg.mode} on {endpoints}): {one_line(exc)}"

    def close(self) -> None:
        for throttle in (self._bad_puts, self._failures, self._zenoh_errors):
            throttle.flush()
        self._pubs.clear()
        self._decls.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def publish(self, name: str, doc: dict) -> None:
        if name in self._pubs:
            self._pubs[name].put(dumps(doc))

    def publish_bytes(self, name: str, payload: bytes, attachment: bytes) -> None:
        """A binary payload (a JPEG) with its JSON metadata as the attachment."""
        if name in self._pubs:
            self._pubs[name].put(payload, attachment=attachment)

    def subscribed(self, name: str) -> bool:
        """Whether anyone subscribes to view key dtxd/<robot>/<name> now: a dict read, for the control thread."""
        return self._subscribed.get(name, False)

    def _matching_changed(self, name: str) -> Callable:
        def callback(status: zenoh.MatchingStatus) -> None:  # on a Zenoh thread
            self._subscribed[name] = status.matching

        return callback

    def _from_zenoh(self, name: str, query: bool) -> Callable:
        def callback(item: zenoh.Sample | zenoh.Query) -> None:  # on a Zenoh thread
            payload = item.payload.to_bytes() if item.payload is not None else b""
            self._loop.call_soon_threadsafe(self._handle, name, payload, item if query else None)

        return callback

    def _handle(self, name: str, payload: bytes, query: zenoh.Query | None) -> None:
        key = f"{self.prefix}/{name}"  # replies go out under the concrete key, whatever the query's
        try:
            if name == "status":
                reply = self._status()
            else:
                reply = self._handlers[name](payload)
                self.accepted += 1
            if query is not None:
                query.reply(key, dumps({"ok": True, **reply}))
        except CommandError as exc:
            self.rejected += 1
            doc = {"ok": False, "key": key, "error": str(exc), "time": time.time()}
            if query is not None:
                self._reply_err(query, doc)
            else:
                if self._bad_puts.allow(key, str(exc)):
                    log.warning("dropped a bad put on %s: %s", key, exc)
                self.publish("error", doc)  # every one: a put answers a put, never more
        except Exception as exc:  # never let a command take the daemon down, nor flood its log
            self.rejected += 1
            self._failed(key, exc)
            doc = {"ok": False, "key": key, "error": "internal error, see the daemon's log", "time": time.time()}
            if query is not None:
                self._reply_err(query, doc)
            else:
                self._safely(key, self.publish, "error", doc)
        finally:
            if query is not None:
                self._safely(key, query.drop)

    def _failed(self, key: str, exc: Exception) -> None:
        what = f"{type(exc).__name__}: {exc}"
        if not self._failures.allow(key, what):
            return
        kind = (key, type(exc).__name__)
        if kind in self._traced or len(self._traced) > 100:
            log.error("command on %s failed: %s", key, what)
        else:
            self._traced.add(kind)
            log.error("command on %s failed: %s", key, what, exc_info=exc)

    def _reply_err(self, query: zenoh.Query, doc: dict) -> None:
        self._safely(doc["key"], query.reply_err, dumps(doc))

    def _safely(self, key: str, fn: Callable, *args) -> None:
        """A Zenoh call on the way out of a command (the querier may be gone): its error is logged, throttled."""
        try:
            fn(*args)
        except Exception as exc:
            if self._zenoh_errors.allow(key, one_line(exc)):
                log.warning("zenoh: %s for %s failed: %s", getattr(fn, "__name__", "a call"), key, one_line(exc))
