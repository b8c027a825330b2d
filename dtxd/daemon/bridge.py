"""The Zenoh bridge: telemetry out, drum targets and commands in, on dtxd/<robot>/...

Keys (payloads are strict JSON with "v": 1, documented in the README):
    state, control, event/hit, error       published
    view/camera, view/dtxnet               published for `dtxd view` (low priority, dropped under congestion)
    status                                 queryable
    cmd/target, cmd/pattern, cmd/estop,    subscriber (put) and queryable (get, with a reply)
    cmd/clear, cmd/sync
    clock                                  queryable: the daemon's wall time, answered at once
    alive                                  liveliness token

Zenoh calls its callbacks on its own threads; they only put the sample or query in a bounded
queue (`Intake`), which the asyncio loop drains at a bounded rate, validating, acting and
replying. So a flood of commands costs the control and bus threads a bounded share of the CPU
(issue 23, item 4): what does not fit is dropped at once, counted (`dropped`, the status
document's `commands_dropped`), summed up in one log line and one `error` message per key and
second, and a dropped `get` is answered "busy". The e-stop has a lane of its own, drained
first, so a flood on the other keys cannot delay it. A bad command never raises out of here,
and a flood of them is logged as one line per key and second, with a count of the rest.

Nothing can keep an e-stop that parses as engage from engaging (issue 33): an e-stop payload is
parsed in the Zenoh callback, and a malformed one is dropped there, before it takes a place in
the lane, counted (`estop_malformed`) and answered or published at once, logged once a second.
An engage supersedes the clears queued before it (answered "superseded"): the lane ahead of it
holds only engages, so the first e-stop handled engages the arm.

A handler may return an awaitable (`cmd/sync`, which queries the sender's clock): it runs as a
task on the loop, a bounded number at once, and its query is answered when it is done, so the
loop goes on draining the other commands meanwhile. `clock` is answered on Zenoh's thread, at a
bounded rate, so that its time is taken as close to the query's arrival as can be.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import inspect
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from dtxd.config import ZenohConfig
from dtxd.daemon.logs import LOG_EVERY, Throttle
from dtxd.drivers import holders
from dtxd.transport import BridgeError, one_line, session_config
from dtxd.wire import CommandError, dumps, parse_estop

log = logging.getLogger(__name__)
COMMANDS = ("cmd/target", "cmd/pattern", "cmd/estop", "cmd/clear", "cmd/sync")
TELEMETRY = ("state", "control", "event/hit", "error")
VIEW = {"view/camera": zenoh.Encoding.IMAGE_JPEG, "view/dtxnet": zenoh.Encoding.APPLICATION_JSON}
URGENT = frozenset({"cmd/estop"})  # the keys of the e-stop's own lane
BATCH = 32  # commands handled in one turn of the loop, before other callbacks get theirs
MAX_TASKS = 16  # commands whose handler awaits (cmd/sync) running at once; more are refused "busy"
CLOCK_RATE, CLOCK_BURST = 50.0, 16  # `clock` queries answered a second, and at once; the rest "busy"
DUPLICATE_WAIT = 2.0  # s a router's client waits to learn whether its robot id is alive already


@dataclass(frozen=True)
class Lane:
    """One queue from Zenoh's threads to the loop: how many may wait, and how many a second are handled.

    A token bucket: `burst` at once, `rate` a second sustained. Measured on the twin (issue 23),
    a bad put costs the loop tens of us and a status query about 70 us: 250 a second is a few per
    cent of one core, while no client of the daemon needs more than tens. Unbounded, 3000 bad
    puts a second cost 6 overruns and a bus error tick in 10 s; bounded, none.
    """

    queue: int
    rate: float
    burst: int


NORMAL = Lane(queue=512, rate=250.0, burst=64)  # targets, pattern, clear and status
ESTOP = Lane(queue=64, rate=50.0, burst=16)  # no operator presses the e-stop 50 times a second


class _Queue:
    """A lane's items and its token bucket; changed under the intake's lock only."""

    def __init__(self, lane: Lane) -> None:
        self.lane, self.items = lane, collections.deque()
        self.tokens, self.stamp = float(lane.burst), time.monotonic()

    def take(self, now: float, most: int) -> int:
        """How many items may be handled now (at most `most`); their tokens are spent."""
        self.tokens = min(float(self.lane.burst), self.tokens + (now - self.stamp) * self.lane.rate)
        self.stamp = now
        n = min(len(self.items), int(self.tokens), most)
        self.tokens -= n
        return n

    def wait(self) -> float:
        """Seconds until the next item may be handled."""
        return max(0.0, (1.0 - self.tokens) / self.lane.rate)


class Bucket:
    """A token bucket for any thread: `burst` at once, `rate` a second sustained."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, burst
        self._lock = threading.Lock()
        self._tokens, self._stamp = float(burst), time.monotonic()

    def allow(self) -> bool:
        with self._lock:
            now = time.monotonic()
            self._tokens = min(float(self.burst), self._tokens + (now - self._stamp) * self.rate)
            self._stamp = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


class Intake:
    """Zenoh's callback threads in, the event loop out: bounded queues, drained at a bounded rate.

    `offer` (any thread) queues or drops; `handle(name, payload, query)` runs on the loop for each
    item queued, in order within a lane, the e-stop's lane first.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, handle: Callable, normal: Lane, estop: Lane) -> None:
        self._loop, self._handle = loop, handle
        self._lock = threading.Lock()
        self._queues = (_Queue(estop), _Queue(normal))  # drained in this order
        self._armed = False  # a drain is scheduled on the loop
        self._timer: asyncio.TimerHandle | None = None  # the drain waiting for tokens (the loop's only)
        self._closed = False
        self.dropped = 0
        self._drops: collections.Counter[str] = collections.Counter()  # by key, since the last report
        self._reporting = False  # a drop report is scheduled
        self.on_drops: Callable[[dict[str, int]], None] | None = None  # on the loop, once a second at most
        self.superseded = 0  # e-stop clears removed unhandled by an engage that came after them
        self.on_superseded: Callable[[str, zenoh.Query], None] | None = None  # answers one, on a Zenoh thread

    def offer(
        self, name: str, payload: Callable[[], bytes], query: zenoh.Query | None, engage: bool | None = None
    ) -> bool:
        """Queue one command (on a Zenoh thread); False when it was dropped.

        `payload` gives its bytes, asked for only when it is queued: a dropped one costs no copy.
        `engage`: an e-stop's, parsed: an engage first removes the clears queued before it.
        """
        q = self._queues[0 if name in URGENT else 1]
        superseded: list[zenoh.Query] = []
        with self._lock:
            if self._closed:
                return False
            if engage:
                kept = [item for item in q.items if item[3] is not False]
                superseded = [item[2] for item in q.items if item[3] is False and item[2] is not None]
                self.superseded += len(q.items) - len(kept)
                q.items = collections.deque(kept)
            full = len(q.items) >= q.lane.queue
            if full:
                self.dropped += 1
                self._drops[name] += 1
                wake, report, self._reporting = False, not self._reporting, True
            else:
                q.items.append((name, payload(), query, engage))
                # An e-stop wakes the loop even while a drain waits for the other lane's tokens.
                wake, report = not self._armed or name in URGENT, False
                self._armed = True
        if wake:
            self._soon(self._drain)
        if report:
            self._soon(self._loop.call_later, LOG_EVERY, self._report)
        for superseded_query in superseded:
            if self.on_superseded is not None:
                self.on_superseded(name, superseded_query)
        return not full

    @property
    def waiting(self) -> int:
        """Commands queued, not yet handled."""
        with self._lock:
            return sum(len(q.items) for q in self._queues)

    def _soon(self, fn: Callable, *args) -> None:
        with contextlib.suppress(RuntimeError):  # a closed loop: the daemon is going, and the command with it
            self._loop.call_soon_threadsafe(fn, *args)

    def _drain(self) -> None:
        """Handle what the buckets allow now (on the loop), and come back for the rest: one timer at most."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        now, batch = time.monotonic(), []
        with self._lock:
            for q in self._queues:
                batch += [q.items.popleft() for _ in range(q.take(now, BATCH - len(batch)))]
            waiting = [q for q in self._queues if q.items]
            again = self._armed = bool(waiting) and not self._closed
            delay = min((0.0 if len(batch) == BATCH else q.wait() for q in waiting), default=0.0)
        for name, payload, query, _ in batch:
            self._handle(name, payload, query)
        if again:
            self._timer = self._loop.call_later(delay, self._drain)

    def _report(self) -> None:
        with self._lock:
            drops, self._drops, self._reporting = dict(self._drops), collections.Counter(), False
        if drops and self.on_drops is not None:
            self.on_drops(drops)

    def close(self) -> list[zenoh.Query]:
        """Take no more; the queries still waiting, for the caller to drop."""
        with self._lock:
            self._closed = True
            left = [query for q in self._queues for _, _, query, _ in q.items if query is not None]
            for q in self._queues:
                q.items.clear()
        self._report()
        return left


def _holder(endpoints: tuple[str, ...] | list[str]) -> str:
    """Who holds a TCP endpoint: another dtxd or another program, named with its pid where /proc shows it."""
    ports = [int(e.rsplit(":", 1)[1]) for e in endpoints if e.startswith("tcp/") and e.rsplit(":", 1)[1].isdigit()]
    found = [h for port in ports for h in holders.of_tcp_port(port)]
    if not found:
        return "another program (another dtxd? `ss -ltnp` names it)"
    kind = "another dtxd" if any(holders.is_dtxd(cmd) for _, cmd in found) else "another program"
    return f"{kind}: {holders.named(found)}"


class Bridge:
    """One Zenoh session and every key of one robot."""

    def __init__(
        self,
        cfg: ZenohConfig,
        robot: str,
        loop: asyncio.AbstractEventLoop,
        handlers: dict[str, Callable[[bytes], dict]],
        status: Callable[[], dict],
        normal: Lane = NORMAL,
        estop: Lane = ESTOP,
        wall: Callable[[], float] = time.time,
    ) -> None:
        """`handlers` by command key: each returns its reply, or an awaitable of it; `wall` is the daemon's clock."""
        self.prefix = f"dtxd/{robot}"
        self._cfg, self._loop, self._handlers, self._status = cfg, loop, handlers, status
        self._wall = wall
        self._tasks: set[asyncio.Task] = set()  # the commands whose handler awaits, running
        self._clock_bucket = Bucket(CLOCK_RATE, CLOCK_BURST)
        self._session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list[object] = []
        self._subscribed: dict[str, bool] = {}  # view key -> anyone subscribes (Zenoh tells us when it changes)
        self.rejected = 0  # bad commands, by put or get
        self.accepted = 0
        self.intake = Intake(loop, self._handle, normal, estop)
        self.intake.on_drops = self._dropped
        self.intake.on_superseded = self._superseded
        self._malformed_lock = threading.Lock()
        self.estop_malformed = 0  # malformed e-stops, dropped in Zenoh's callback before they took a place
        self._malformed_held: list = [0, ""]  # those not yet logged and published, and the last one's error
        self._malformed_window = False  # one was logged less than a second ago: the rest are summed up
        self._lanes = {"normal": normal, "estop": estop}
        in_the_last = "in the last {s:.1f} s (the last: {last})"
        self._bad_puts = Throttle(loop, "dropped {n:,} more bad puts on {key} " + in_the_last, logger=log)
        self._failures = Throttle(loop, "{n:,} more commands on {key} failed " + in_the_last, logger=log)
        self._zenoh_errors = Throttle(loop, "{n:,} more Zenoh calls for {key} failed " + in_the_last, logger=log)
        self._traced: set[tuple[str, str]] = set()  # (key, exception type): its traceback is logged once

    @property
    def dropped(self) -> int:
        """Commands dropped unhandled: more were waiting than their lane holds."""
        return self.intake.dropped

    @property
    def waiting(self) -> int:
        """Commands queued for the loop, not yet handled."""
        return self.intake.waiting

    def open(self) -> None:
        """Open the session and declare every key; BridgeError (one line) if that cannot be done."""
        try:
            s = self._session = zenoh.open(session_config(self._cfg))
            if self._cfg.mode == "client":
                self._check_unique(s)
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
            self._decls.append(s.declare_queryable(f"{self.prefix}/clock", self._clock, complete=True))
            self._decls.append(s.liveliness().declare_token(f"{self.prefix}/alive"))
        except zenoh.ZError as exc:
            self.close()
            raise BridgeError(self._open_error(exc)) from None
        except BridgeError:
            self.close()
            raise
        if self._cfg.mode == "client":
            log.info("zenoh: client of %s", ", ".join(self._cfg.connect) or "the config file's routers")
        else:
            log.info("zenoh: %s on %s", self._cfg.mode, ", ".join(self._cfg.listen) or "-")

    def _check_unique(self, s: zenoh.Session) -> None:
        """A router's client: BridgeError if a daemon of the same robot id is alive already (its commands
        would reach both). A peer that listens finds out by its endpoint being in use."""
        key = f"{self.prefix}/alive"
        if any(r.ok is not None for r in s.liveliness().get(key, timeout=DUPLICATE_WAIT)):
            where = ", ".join(self._cfg.connect) or "the router"
            raise BridgeError(f"{key} is alive already on {where}: is another dtxd running with this robot id?")

    def _clock(self, query: zenoh.Query) -> None:
        """`clock` (on a Zenoh thread): the daemon's wall time now, for a client's NTP-style offset."""
        now = self._wall()
        key = f"{self.prefix}/clock"
        try:
            if self._clock_bucket.allow():
                query.reply(key, dumps({"time": now}))
            else:
                error = f"busy: at most {CLOCK_RATE:g} clock queries answered a second"
                query.reply_err(dumps({"ok": False, "key": key, "error": error, "time": now}))
            query.drop()
        except Exception as exc:  # the querier may be gone
            if self._zenoh_errors.allow(key, one_line(exc)):
                log.warning("zenoh: the reply on %s failed: %s", key, one_line(exc))

    async def ask(self, key: str, payload: bytes, timeout: float) -> tuple[float, bytes, float] | None:
        """A get on `key` from the loop, without blocking it: (wall time sent, the first reply's payload,
        wall time it came), or None when nothing answered within `timeout` s.

        The arrival is stamped on Zenoh's thread, as the reply comes, not when the loop gets to it.
        """
        if self._session is None:
            return None
        done: asyncio.Future = self._loop.create_future()

        def settle(result) -> None:  # on the loop
            if not done.done():
                done.set_result(result)

        def on_reply(reply: zenoh.Reply) -> None:  # on a Zenoh thread
            t1 = self._wall()
            if reply.ok is not None:
                self._soon(settle, (reply.ok.payload.to_bytes(), t1))

        def on_done() -> None:  # the get is over: every reply came, or the timeout
            self._soon(settle, None)

        t0 = self._wall()
        try:
            self._session.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload, timeout=timeout)
        except zenoh.ZError as exc:
            raise CommandError(f"cannot query {key}: {one_line(exc)}") from None
        try:
            got = await asyncio.wait_for(done, timeout + 1.0)
        except TimeoutError:
            return None
        return None if got is None else (t0, *got)

    def _soon(self, fn: Callable, *args) -> None:
        with contextlib.suppress(RuntimeError):  # a closed loop: the daemon is going
            self._loop.call_soon_threadsafe(fn, *args)

    def _open_error(self, exc: zenoh.ZError) -> str:
        text = str(exc)
        where = [e for e in (*self._cfg.listen, *self._cfg.connect) if e in text]
        endpoints = ", ".join(where or self._cfg.listen or self._cfg.connect) or "-"
        if "in use" in text or "os error 98" in text:
            return f"{endpoints} is in use by {_holder(where or self._cfg.listen)}"
        return f"cannot open the Zenoh session ({self._cfg.mode} on {endpoints}): {one_line(exc)}"

    def close(self) -> None:
        for task in list(self._tasks):
            task.cancel()  # its query is dropped as it ends; the querier's own timeout covers a loop that stops first
        for query in self.intake.close():
            self._safely(f"{self.prefix}/status", query.drop)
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
        def callback(item: zenoh.Sample | zenoh.Query) -> None:  # on a Zenoh thread: as little as can be
            def payload() -> bytes:
                return item.payload.to_bytes() if item.payload is not None else b""

            engage = None
            if name in URGENT:  # parsed here: a malformed e-stop never takes a place in the lane
                data = payload()
                try:
                    engage = parse_estop(data).engage
                except CommandError as exc:
                    self._malformed(name, item if query else None, str(exc))
                    return
                payload = lambda: data  # noqa: E731
            if not self.intake.offer(name, payload, item if query else None, engage) and query:
                self._busy(name, item)

        return callback

    def _malformed(self, name: str, query: zenoh.Query | None, error: str) -> None:
        """A malformed e-stop (on a Zenoh thread): counted, a get answered; the first in a second logged."""
        key = f"{self.prefix}/{name}"
        doc = {"ok": False, "key": key, "error": error, "time": self._wall()}
        if query is not None:
            self._reply_err(query, doc)
            self._safely(key, query.drop)
        with self._malformed_lock:
            self.estop_malformed += 1
            first, self._malformed_window = not self._malformed_window, True
            if not first:
                self._malformed_held[0] += 1
            self._malformed_held[1] = error
        if first:
            self._soon(self._malformed_first, key, doc, query is None)

    def _malformed_first(self, key: str, doc: dict, put: bool) -> None:
        """On the loop: the first malformed e-stop of a second, logged (and published for a put) as a bad command."""
        self.rejected += 1
        log.warning("dropped a malformed e-stop on %s: %s", key, doc["error"])
        if put:
            self._safely(key, self.publish, "error", doc)
        self._loop.call_later(LOG_EVERY, self._malformed_summary, key)

    def _malformed_summary(self, key: str) -> None:
        """On the loop, a second after the first: the malformed e-stops since, in one line and one `error`."""
        with self._malformed_lock:
            (n, last), self._malformed_held = self._malformed_held, [0, ""]
            self._malformed_window = n > 0  # more came: the next second is summed up too
        if not n:
            return
        self.rejected += n
        error = f"dropped {n:,} more malformed e-stops on {key} in the last {LOG_EVERY:.1f} s (the last: {last})"
        log.warning("%s", error)
        self._safely(key, self.publish, "error", {"ok": False, "key": key, "error": error, "time": self._wall()})
        self._loop.call_later(LOG_EVERY, self._malformed_summary, key)

    def _superseded(self, name: str, query: zenoh.Query) -> None:
        """A clear's get that a later engage removed unhandled (on a Zenoh thread): told so."""
        key = f"{self.prefix}/{name}"
        error = "superseded: an e-stop engage came after this clear, before it was handled; the e-stop is engaged"
        self._reply_err(query, {"ok": False, "key": key, "error": error, "time": self._wall()})
        self._safely(key, query.drop)

    def _busy(self, name: str, query: zenoh.Query) -> None:
        """Answer a dropped get at once, on the Zenoh thread (a put gets nothing: its sender asked for none)."""
        key = f"{self.prefix}/{name}"
        lane = self._lanes["estop" if name in URGENT else "normal"]
        error = f"busy: {lane.queue} commands waiting, at most {lane.rate:g} handled a second; this one was dropped"
        try:
            query.reply_err(dumps({"ok": False, "key": key, "error": error, "time": self._wall()}))
            query.drop()
        except Exception:  # the querier may be gone; the drop is counted all the same
            pass

    def _dropped(self, drops: dict[str, int]) -> None:
        """Once a second at most, on the loop: what the intake dropped, in the log and on `error`."""
        for name, n in drops.items():
            key = f"{self.prefix}/{name}"
            lane = self._lanes["estop" if name in URGENT else "normal"]
            error = f"dropped {n:,} commands on {key}: more than {lane.queue} waiting, {lane.rate:g} handled a second"
            log.warning("%s", error)
            self._safely(key, self.publish, "error", {"ok": False, "key": key, "error": error, "time": self._wall()})

    def _handle(self, name: str, payload: bytes, query: zenoh.Query | None) -> None:
        key = f"{self.prefix}/{name}"  # replies go out under the concrete key, whatever the query's
        try:
            if name == "status":
                reply = self._status()
            elif name not in self._handlers:
                raise CommandError(f"{key} is not served by this daemon")
            else:
                reply = self._handlers[name](payload)
                if inspect.isawaitable(reply):
                    self._start(key, reply, query)
                    query = None  # the task answers it, and drops it
                    return
                self.accepted += 1
            if query is not None:
                query.reply(key, dumps({"ok": True, **reply}))
        except CommandError as exc:
            self._refused(key, query, exc)
        except Exception as exc:  # never let a command take the daemon down, nor flood its log
            self._internal(key, query, exc)
        finally:
            if query is not None:
                self._safely(key, query.drop)

    def _start(self, key: str, reply, query: zenoh.Query | None) -> None:
        """Run an awaiting handler as a task of the loop; CommandError ("busy") when MAX_TASKS run."""
        if len(self._tasks) >= MAX_TASKS:
            if inspect.iscoroutine(reply):
                reply.close()  # never started: no "never awaited" warning
            raise CommandError(f"busy: {MAX_TASKS} commands that wait for an answer are running; ask again")
        task = self._loop.create_task(self._finish(key, reply, query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _finish(self, key: str, reply, query: zenoh.Query | None) -> None:
        try:
            doc = await reply
            self.accepted += 1
            if query is not None:
                query.reply(key, dumps({"ok": True, **doc}))
        except CommandError as exc:
            self._refused(key, query, exc)
        except Exception as exc:
            self._internal(key, query, exc)
        finally:
            if query is not None:
                self._safely(key, query.drop)

    def _refused(self, key: str, query: zenoh.Query | None, exc: CommandError) -> None:
        self.rejected += 1
        doc = {"ok": False, "key": key, "error": str(exc), "time": self._wall()}
        if query is not None:
            self._reply_err(query, doc)
        else:
            if self._bad_puts.allow(key, str(exc)):
                log.warning("dropped a bad put on %s: %s", key, exc)
            self.publish("error", doc)  # every one: a put answers a put, never more

    def _internal(self, key: str, query: zenoh.Query | None, exc: Exception) -> None:
        self.rejected += 1
        self._failed(key, exc)
        doc = {"ok": False, "key": key, "error": "internal error, see the daemon's log", "time": self._wall()}
        if query is not None:
            self._reply_err(query, doc)
        else:
            self._safely(key, self.publish, "error", doc)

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
