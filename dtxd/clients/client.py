"""The command-line Zenoh clients: target, pattern, estop, status (and status --all) and watch.

Each opens a Zenoh session in client mode to the daemon's endpoint (tcp/127.0.0.1:7447 by
default), so nothing is needed but a running dtxd. Commands use `get`, so the daemon's reply
(ok, or the error that names the problem) is printed and sets the exit code.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import deque

import zenoh

from dtxd.config import ZenohConfig
from dtxd.transport import BridgeError, one_line, session_config
from dtxd.wire import clock_offset, dumps, parse_clock

TIMEOUT = 3.0  # s to wait for the daemon's reply
SILENCE = 1.0  # s without a sample (the daemon publishes every tick, in every mode) before asking if it is there
WATCHED = ("control", "event/hit", "error")  # the keys `watch` shows, a line each
# `state` gives no line of its own: its joint angles go into the next control line.
CLOCK_EXCHANGES = 8  # queries of a daemon's clock for its offset (the least delayed one counts)
BUSY_WAIT = 0.05  # s before asking again a daemon that answered "busy" (it refills a query each 20 ms)


class ClientError(RuntimeError):
    """The daemon could not be reached or refused the command."""


class CommandRefused(ClientError):
    """The daemon answered with an error: the command's input was wrong (the message says why)."""


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """A client session to the daemon's endpoint; ClientError (one line) when it cannot be opened."""
    try:
        return zenoh.open(session_config(cfg, client=True))
    except BridgeError as exc:
        raise ClientError(str(exc)) from None
    except zenoh.ZError as exc:
        where = ", ".join(cfg.connect or cfg.listen)
        raise ClientError(f"cannot reach a dtxd daemon at {where}: {one_line(exc)}") from None


def alive(session: zenoh.Session) -> list[str]:
    """The robots whose daemon is alive (their liveliness tokens dtxd/<robot>/alive), sorted."""
    replies = session.liveliness().get("dtxd/*/alive", timeout=TIMEOUT)
    return sorted({str(r.ok.key_expr).split("/")[1] for r in replies if r.ok is not None})


def find_robot(session: zenoh.Session, robot: str | None) -> str:
    """The robot to talk to: the one given, or the only daemon alive."""
    if robot:
        return robot
    found = alive(session)
    if len(found) != 1:
        raise ClientError(f"{'no daemon' if not found else 'several daemons: ' + ', '.join(found)} alive; give --robot")
    return found[0]


def request(cfg: ZenohConfig, robot: str | None, key: str, doc: dict | None) -> dict:
    """`get` on dtxd/<robot>/<key> with the document as payload; the daemon's reply."""
    with open_session(cfg) as s:
        robot = find_robot(s, robot)
        payload = dumps(doc) if doc is not None else None
        try:
            replies = list(s.get(f"dtxd/{robot}/{key}", payload=payload, timeout=TIMEOUT))
        except zenoh.ZError as exc:  # a robot id that is no key expression, say
            raise ClientError(f"cannot ask dtxd/{robot}/{key}: {one_line(exc)}") from None
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            raise CommandRefused(refusal(reply.err.payload.to_bytes()))
    raise ClientError(f"no reply from dtxd/{robot}/{key} within {TIMEOUT} s")


def clock_of(session: zenoh.Session, robot: str, exchanges: int = CLOCK_EXCHANGES) -> tuple[float, float] | None:
    """The daemon's clock minus this machine's, NTP-style over dtxd/<robot>/clock, and its uncertainty
    (half the smallest round trip), in s; None when the daemon does not answer its clock.

    A "busy" reply (the daemon's rate reached) is asked again after BUSY_WAIT, at most `exchanges` times."""
    key, got, busy = f"dtxd/{robot}/clock", [], 0
    while len(got) < exchanges:
        t0 = time.time()
        replies = session.get(key, timeout=TIMEOUT)
        try:
            reply = replies.recv()  # the first reply, as it comes
        except zenoh.ZError:  # none: the query ended without one
            break
        t1 = time.time()
        for _ in replies:  # the end of the query
            pass
        if reply.ok is None:
            busy += 1
            if not _busy(reply.err) or busy > exchanges:
                break
            time.sleep(BUSY_WAIT)
            continue
        try:
            got.append((t0, parse_clock(reply.ok.payload.to_bytes()), t1))
        except ValueError:
            break
    if not got:
        return None
    ours_minus_theirs, uncertainty = clock_offset(got)
    return -ours_minus_theirs, uncertainty


def _busy(err: zenoh.ReplyError | None) -> bool:
    """Whether an error reply is the daemon's "busy" (its rate reached), not a fault."""
    try:
        return err is not None and str(json.loads(err.payload.to_bytes()).get("error", "")).startswith("busy")
    except (ValueError, AttributeError):
        return False


def status_all(cfg: ZenohConfig) -> list[dict]:
    """`dtxd status --all`: every live robot's mode, model type, clock offset from here and last tick."""
    rows = []
    with open_session(cfg) as s:
        robots = alive(s)
        if not robots:
            raise ClientError("no daemon alive")
        for robot in robots:
            row: dict = {"robot": robot}
            try:
                replies = list(s.get(f"dtxd/{robot}/status", timeout=TIMEOUT))
                ok = next((r.ok for r in replies if r.ok is not None), None)
                status = json.loads(ok.payload.to_bytes()) if ok is not None else None
            except (zenoh.ZError, ValueError):
                status = None
            clock = clock_of(s, robot)
            now = time.time()
            if clock is not None:
                row["offset"], row["uncertainty"] = clock
            if status is None:
                row["error"] = "no status reply"
            else:
                row["mode"], row["reason"] = status.get("mode"), status.get("reason", "")
                row["model"] = (status.get("model") or {}).get("type") or status.get("controller")
                last = status.get("last_tick")
                if isinstance(last, dict):
                    row["tick"] = last.get("tick")
                    if clock is not None and isinstance(last.get("time"), int | float):
                        row["tick_age"] = now + clock[0] - last["time"]
            rows.append(row)
    return rows


def status_lines(rows: list[dict]) -> list[str]:
    """The table of `dtxd status --all`."""
    lines = [f"{'robot':16s} {'mode':6s} {'model':8s} {'clock offset':>22s}  last tick"]
    for r in rows:
        offset = f"{r['offset']:+.4f} s +-{r['uncertainty']:.4f}" if "offset" in r else "no clock reply"
        if "error" in r:
            lines.append(f"{r['robot']:16s} {'-':6s} {'-':8s} {offset:>22s}  {r['error']}")
            continue
        tick = "-" if r.get("tick") is None else str(r["tick"])
        if "tick_age" in r:
            tick += f" ({r['tick_age']:.2f} s ago)"
        mode = r["mode"] or "-"
        lines.append(f"{r['robot']:16s} {mode:6s} {r['model'] or '-':8s} {offset:>22s}  {tick}")
    return lines


def refusal(payload: bytes) -> str:
    """The one line of an error reply: the daemon's "error", or Zenoh's own text without its Rust source paths."""
    try:
        doc = json.loads(payload)
    except ValueError:
        doc = None
    if isinstance(doc, dict) and isinstance(doc.get("error"), str):
        return doc["error"]
    return one_line(payload.decode("utf-8", "replace")) or "refused"


class Presence:
    """Whether the daemon is still there: its liveliness token withdrawn, or none found after a silence.

    A client whose only link is to the daemon itself (the default: it connects to the daemon's
    endpoint) is told of no withdrawal when the daemon is killed: the link just drops. So after
    SILENCE s without a sample it asks for the token again, and then finds none at once.
    """

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.session, self.prefix = session, prefix
        # Declared before the check that the daemon is there, so that no going away is missed.
        self._tokens = session.liveliness().declare_subscriber(f"{prefix}/alive", zenoh.handlers.FifoChannel(16))
        if not self._alive():
            raise ClientError(f"no daemon {prefix} alive")
        self._heard = self._asked = time.monotonic()

    def _alive(self) -> bool:
        return any(r.ok is not None for r in self.session.liveliness().get(f"{self.prefix}/alive", timeout=TIMEOUT))

    def heard(self) -> None:
        """A sample came from the daemon."""
        self._heard = time.monotonic()

    def gone(self) -> bool:
        """True once the daemon has gone (stopped, or killed)."""
        token = self._tokens.try_recv()
        if token is not None and token.kind == zenoh.SampleKind.DELETE:
            return True
        now = time.monotonic()
        if now - max(self._heard, self._asked) < SILENCE:
            return False
        self._asked = now
        return not self._alive()

    def error(self) -> ClientError:
        """The error of a client whose daemon went away."""
        p = self.prefix
        return ClientError(f"daemon {p} is gone: its liveliness token {p}/alive was withdrawn or its link dropped")


def follow(session: zenoh.Session, robot: str | None) -> Presence:
    """The presence of the daemon of `robot` (or of the only one alive); ClientError if it is not alive."""
    return Presence(session, f"dtxd/{find_robot(session, robot)}")


def watch(cfg: ZenohConfig, robot: str | None, out=None, seconds: float | None = None) -> None:
    """A live view: one line per control tick, and every hit and error as it comes.

    It follows the daemon (`Presence`): when the daemon goes, stopped or killed, it says so and
    raises ClientError (exit 2 from the CLI).
    """
    out = out or sys.stdout
    with open_session(cfg) as s:
        daemon = follow(s, robot)
        prefix = daemon.prefix
        # Key by key, the ones it shows: a locked config (ACL) lets a viewer subscribe to no more.
        samples: deque[tuple[str, bytes]] = deque(maxlen=256)  # the newest, if it falls behind
        for key in (*WATCHED, "state"):
            s.declare_subscriber(f"{prefix}/{key}", lambda smp, key=key: samples.append((key, smp.payload.to_bytes())))
        end = time.monotonic() + seconds if seconds else None
        print(f"watching {prefix} (Ctrl-C to stop)", file=out, flush=True)
        angle: list | None = None  # the newest state's joint angles
        while end is None or time.monotonic() < end:
            if samples:
                daemon.heard()
                key, payload = samples.popleft()
                if key == "state":
                    angle = _angles(payload, angle)
                    continue
                line = _line(key, payload, angle)
                if line is not None:
                    print(line, file=out, flush=True)
                continue
            if daemon.gone():
                print(f"daemon {prefix} is gone", file=out, flush=True)
                raise daemon.error()
            time.sleep(0.01)


def _angles(payload: bytes, before: list | None) -> list | None:
    """The joint angles of a `state` sample (null ones as None); `before` for a payload it cannot read."""
    try:
        angle = json.loads(payload)["angle"]
    except (ValueError, KeyError, TypeError):
        return before
    if angle is None:  # the servo bus in error
        return [None, None] if before is None else [None] * len(before)
    ok = isinstance(angle, list) and all(a is None or isinstance(a, int | float) for a in angle)
    return angle if ok else before


def _line(key: str, payload: bytes, angle: list | None = None) -> str | None:
    """The line for a sample on `key`, a control line with the joint `angle`s (rad); None for one it cannot read."""
    try:
        doc = json.loads(payload)
        if key == "control":  # a null (no value: NaN on the daemon's side) shows as nan
            target = max(_values(doc["target"]), default=0.0)
            predicted = max(_values(doc.get("predicted") or []), default=math.nan)
            cmd = ", ".join(f"{_num(u):+.2f}" for u in doc["command"])
            joints = "" if angle is None else f"  angle [{', '.join(f'{_num(a):+.2f}' for a in angle)}] rad"
            return (
                f"tick {doc['tick']:6d} {doc['mode']:5s} target(max) {target:4.2f} predicted(max) {predicted:5.2f}"
                f" measured {_num(doc['measured']):5.2f}  u [{cmd}] N m{joints}"
                f"  compute {_num(doc['compute_ms']):5.1f} ms  slack {_num(doc['slack_ms']):6.1f} ms"
                f"  overruns {doc['overruns']}"
            )
        if key == "event/hit":
            return f"HIT volume {doc['volume']:.2f}"
        if key == "error":
            return f"ERROR {doc.get('key', doc.get('source', ''))}: {doc.get('error')}"
    except (ValueError, KeyError, TypeError, AttributeError):
        return None
    return None


def _num(x: float | None) -> float:
    return math.nan if x is None else x


def _values(xs: list) -> list[float]:
    return [x for x in xs if x is not None]
