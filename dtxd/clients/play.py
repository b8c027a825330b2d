"""`dtxd play FILE.mid`: a MIDI score onto one or more arms, in time.

What it does, in order; nothing is scheduled before the last check has passed:

1. Reads the score (`dtxd.clients.score`: the tempo map, bars, tracks, velocities).
2. Maps each note onto robots: `--part KEY:ROBOT` (KEY: `#N` a track index, an integer a MIDI
   note number, else a track name), the notes no part takes onto every `--robot`; with neither,
   every note onto the only robot alive.
3. Asks each robot, alive by its liveliness token, for its status: its control rate and
   T_control, and the model it runs (type and sha256).
4. Turns each robot's notes into strikes: notes within half a tick of each other are one strike
   (the louder), its volume o from the velocity (`VolumeCurve`, linear: 0.4..1.6, `--volume
   LOW:HIGH`, or with `--volume model` the model's range from the playability table
   PLAYABILITY, velocity 127 the loudest strike the model lands; 0.4..1.6 for a model the
   table does not hold, with a line saying so). A
   strike less than 2 ticks after the robot's previous one cannot be played: all of them are
   listed (bar, time, robot, gap), and play refuses to start (exit 65) unless
   `--skip-unplayable`, which drops them and says so. The strikes closer after the previous
   one than the model lands their volume at (the table's shortest gap) are listed as a
   warning, by bar and time, and played.
5. Has each daemon measure this machine's clock (`cmd/sync`: the daemon queries
   `dtxd/clock/<sender>`, which this process answers), so that its "at" times land on the
   daemon's clock.
6. Starts at now + max(--lead, the largest horizon T_control / rate + 0.5 s), schedules the
   hits progressively (up to AHEAD s before their time, 64 a get, so that a refusal is seen),
   and shows the bar, the hits sent and those landed (a robot's `event/hit` within +-1 tick of
   a hit sent, its time brought onto this clock with the measured offset).

Every hit carries the sender id `play-<host>-<pid>`; on Ctrl-C, an error, or the stop of a
`--loop`, play sends `cmd/clear` for that sender to each robot, and nothing else.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import json
import math
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from dtxd import assets
from dtxd.clients.client import TIMEOUT, ClientError, alive, find_robot, open_session, refusal
from dtxd.clients.score import Note, Score, ScoreError, VolumeCurve, read_score
from dtxd.config import ZenohConfig, check_robot_id
from dtxd.wire import MAX_HITS, MAX_PAYLOAD, MAX_VOLUME, dumps

TICKS_APART = 2  # a strike needs this many ticks after the robot's previous one
AHEAD = 8.0  # s: a hit is scheduled at most this long before its time
HORIZON_MARGIN = 0.5  # s beyond a robot's horizon before the first hit
DEFAULT_LEAD = 2.0  # s
MAX_LEAD = 600.0  # s
SYNC_TIMEOUT = 8.0  # s for a daemon's clock sync (8 queries of 0.5 s at most)
LANDED = 1.5  # ticks: a hit within +-1 tick of a strike's tick, the strike's time being anywhere in its tick
TURN = 0.1  # s between the turns of the schedule loop
EXIT_UNPLAYABLE = 65  # EX_DATAERR: the score asks for what the arms cannot play


class Unplayable(ScoreError):
    """Strikes too close for their robot: `lines` lists them, the message sums up."""

    exit_code = EXIT_UNPLAYABLE

    def __init__(self, message: str, lines: list[str]) -> None:
        super().__init__(message)
        self.lines = lines


# -- the mapping of notes onto robots ----------------------------------------------------
@dataclass(frozen=True)
class Part:
    """`--part KEY:ROBOT`: the notes KEY picks go to ROBOT."""

    key: str
    robot: str

    def matches(self, note: Note) -> bool:
        k = self.key
        if k.startswith("#"):
            return note.track == int(k[1:])
        if k.isdigit():
            return note.note == int(k)
        return note.track_name == k

    def __str__(self) -> str:
        return f"{self.key}:{self.robot}"


def parse_part(text: str) -> Part:
    """KEY:ROBOT, split at the last colon (robot ids have none); ScoreError naming what is wrong."""
    key, sep, robot = text.rpartition(":")
    if not sep or not key or not robot:
        raise ScoreError(f"--part {text!r}: give KEY:ROBOT (KEY: #N a track, a MIDI note number, or a track name)")
    try:
        check_robot_id(robot, "--part's robot")
    except ValueError as exc:
        raise ScoreError(str(exc)) from None
    if key.startswith("#") and not key[1:].isdigit():
        raise ScoreError(f"--part {text!r}: a track index is # and a number, e.g. #1")
    if key.isdigit() and not 0 <= int(key) <= 127:
        raise ScoreError(f"--part {text!r}: a MIDI note number is 0..127")
    return Part(key, robot)


def parse_volume(text: str | None) -> VolumeCurve:
    """--volume LOW:HIGH, the o of velocities 1 and 127 (0 < LOW <= HIGH <= 2); the default curve without it."""
    if text is None or text == MODEL_RANGE:  # the model's range is known only once its daemon answers
        return VolumeCurve()
    low, sep, high = text.partition(":")
    try:
        lo, hi = float(low), float(high)
    except ValueError:
        raise ScoreError(f"--volume {text!r}: give LOW:HIGH, the o of velocities 1 and 127, e.g. 0.4:1.6") from None
    if not sep or not (math.isfinite(lo) and math.isfinite(hi)) or not (0 < lo <= hi <= MAX_VOLUME):
        raise ScoreError(f"--volume {text!r}: the volumes must be 0 < LOW <= HIGH <= {MAX_VOLUME:g}")
    return VolumeCurve(lo, hi)


def assign(score: Score, parts: Sequence[Part], robots: Sequence[str]) -> dict[str, list[Note]]:
    """The notes of each robot, in time order; ScoreError for a part that takes no note or a robot given none."""
    out: dict[str, list[Note]] = {r: [] for r in [*robots, *(p.robot for p in parts)]}
    taken = collections.Counter()
    for note in score.notes:
        mine = [p for p in parts if p.matches(note)]
        for p in mine:
            taken[p] += 1
        for robot in dict.fromkeys([p.robot for p in mine] or list(robots)):
            out[robot].append(note)
    tracks = sorted({(n.track, n.track_name) for n in score.notes})
    named = ", ".join(f"#{i} {name!r}" for i, name in tracks)
    for p in parts:
        if not taken[p]:
            raise ScoreError(f"{score.path}: --part {p} takes no note (the tracks with notes: {named})")
    for robot, notes in out.items():
        if not notes:
            raise ScoreError(f"{score.path}: no notes for {robot}")
    return out


# -- strikes and what cannot be played ---------------------------------------------------
@dataclass(frozen=True)
class Strike:
    """What one robot is asked to play once: notes within half a tick of each other, as the loudest of them."""

    time: float  # s from the start of the score
    volume: float  # o
    bar: int
    notes: int  # how many notes it plays


@dataclass(frozen=True)
class Arm:
    """A robot as play needs it: its rate and horizon (its status), its clock (cmd/sync)."""

    robot: str
    rate: float  # Hz
    T_control: int
    offset: float = 0.0  # s: the daemon's clock minus this machine's
    uncertainty: float = math.nan
    mode: str = "run"  # when asked
    reason: str = ""
    controller: str = ""  # what its status names: the daemon's controller, its model's type and sha256
    model_type: str | None = None
    model_sha256: str | None = None

    @property
    def period(self) -> float:
        return 1.0 / self.rate

    @property
    def horizon(self) -> float:
        return self.T_control / self.rate


def strikes(notes: Sequence[Note], period: float, curve: VolumeCurve) -> list[Strike]:
    """One robot's notes as strikes: those within half a tick of the first of a group are one, the loudest."""
    out: list[Strike] = []
    group: list[Note] = []

    def close() -> None:
        loud = max(group, key=lambda n: (n.velocity, -n.time))
        out.append(Strike(loud.time, curve(loud.velocity), loud.bar, len(group)))

    for note in sorted(notes, key=lambda n: n.time):
        if group and note.time - group[0].time >= period / 2:
            close()
            group = []
        group.append(note)
    if group:
        close()
    return out


@dataclass(frozen=True)
class Refused:
    """A strike too close after the previous one on its robot."""

    robot: str
    strike: Strike
    gap: float  # s after the previous strike kept
    join: bool = False  # at the join of two rounds of --loop

    def line(self, bar_offset: int = 0) -> str:
        where = " (the loop's join: the first strike after the last)" if self.join else ""
        return (
            f"  bar {self.strike.bar + bar_offset}, {self.strike.time:.3f} s, {self.robot}: "
            f"{1e3 * self.gap:.0f} ms after the previous strike{where}"
        )


@dataclass
class Plan:
    """One robot's strikes: those of the first round, and those of each round after it (--loop)."""

    arm: Arm
    first: list[Strike]
    again: list[Strike]
    refused: list[Refused] = field(default_factory=list)


def plan(arm: Arm, all_strikes: list[Strike], seconds: float, loop: bool) -> Plan:
    """Keep the strikes at least TICKS_APART ticks after the previous kept one; list the others.

    With --loop the first strike of a round after the first also follows the last of the round
    before (`seconds` apart, the score's length): if that is too close, it is refused there.
    """
    least = TICKS_APART * arm.period - 1e-9
    kept, refused = [], []
    for s in all_strikes:
        if kept and s.time - kept[-1].time < least:
            refused.append(Refused(arm.robot, s, s.time - kept[-1].time))
        else:
            kept.append(s)
    again = list(kept)
    if loop and kept:
        join = seconds - kept[-1].time + kept[0].time
        if join < least:
            refused.append(Refused(arm.robot, kept[0], join, join=True))
            again = kept[1:]
    return Plan(arm, kept, again, refused)


def timed(p: Plan, start: float, seconds: float, loop: bool) -> Iterator[tuple[float, Strike]]:
    """Each strike of the plan with its time from `start`: the first round's, then with --loop each
    later round's, `seconds` (the score's length) apart, for as long as it is asked."""
    rounds = 0
    while True:
        for s in p.first if rounds == 0 else p.again:
            yield start + rounds * seconds + s.time, s
        rounds += 1
        if not loop or not p.again:
            return


# -- what the robot's model can play (issue 34) -------------------------------------------
PLAYABILITY = "models/default/playability.json"  # per model: dtxd.experiments.playability writes it
# --volume model: velocity 127 asks the loudest strike the model lands. A named option, not the default:
# in the fleet's two-arm play it gave 2-3 unrequested hits in 16 notes per arm where the 0.4:1.6 map gives 0-1.
MODEL_RANGE = "model"
VELOCITY_FLOOR = 0.4  # o of velocity 1 where the model lands it: the low end of the map before tables
LEVEL_SLACK = 0.05  # o: a strike this much above a level tabulated takes that level's gap


@dataclass(frozen=True)
class Reach:
    """What a robot's model can play: the velocity map of `--volume model`, and the shortest gap per volume.

    `gaps` holds (asked o, the shortest gap in s after the previous strike at which that volume
    lands, None where not even its isolated notes do), measured with trains of one volume.
    """

    curve: VolumeCurve
    source: str  # a line saying where the map comes from
    gaps: tuple[tuple[float, float | None], ...] = ()
    loudest: float | None = None  # o: the loudest strike the model lands
    arm_loudest: float | None = None  # o: the oracle's, the arm's own limit

    def shortest_gap(self, volume: float) -> float | None:
        """The shortest gap (s) at which a strike of `volume` lands: that of the lowest level tabulated at or
        above it (a louder strike needs at least as long a wind-up), the top level's above them all.
        math.inf: not even isolated; None: no table."""
        if not self.gaps:
            return None
        at_or_above = [g for o, g in self.gaps if o >= volume - LEVEL_SLACK] or [self.gaps[-1][1]]
        return math.inf if at_or_above[0] is None else at_or_above[0]


def load_playability(path: Path | None = None) -> dict | None:
    """The shipped playability table (PLAYABILITY), or the one at `path`; None where there is none or unreadable."""
    path = path or assets.path(PLAYABILITY)
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("models"), list) else None


def reach_of(arm: Arm, table: dict | None) -> Reach:
    """The robot's Reach from the table entry of the model its status names (by sha256); else today's map."""
    fallback = VolumeCurve()
    what = f"{arm.model_type} ({arm.model_sha256[:12]})" if arm.model_sha256 else f"controller {arm.controller!r}"
    entry = None
    if table is not None and arm.model_sha256:
        entry = next((m for m in table["models"] if m.get("sha256") == arm.model_sha256), None)
    oracle = (table or {}).get("oracle") or {}
    arm_loudest = oracle.get("loudest") if isinstance(oracle.get("loudest"), float | int) else None
    if entry is None or not entry.get("map"):
        why = "no playability table" if table is None else f"no playability entry for {what}"
        return Reach(
            fallback,
            f"{arm.robot}: {why}: velocities 1..127 -> o {fallback.low:g}..{fallback.high:g}, "
            f"{_db(fallback.low)}..{_db(fallback.high)} (the map before tables; --volume LOW:HIGH sets it)",
            arm_loudest=arm_loudest,
        )
    low, high = float(entry["map"]["low"]), float(entry["map"]["high"])
    curve = VolumeCurve(low, high)
    gaps = tuple(sorted((float(g["asked"]), g.get("shortest_gap_s")) for g in entry.get("gaps", [])))
    limit = f"; the arm's own, the oracle's: o {arm_loudest:.2f}" if arm_loudest else ""
    source = (
        f"{arm.robot}: velocities 1..127 -> o {low:.2f}..{high:.2f}, {_db(low)}..{_db(high)}: "
        f"velocity 127 asks the loudest strike {what} lands (o {high:.2f}{limit}; {PLAYABILITY})"
    )
    return Reach(curve, source, gaps, float(entry["loudest"]), arm_loudest)


def _db(o: float) -> str:
    """o as dB re o = 1 (the median hit of the calibration: o is a band-peak amplitude)."""
    return f"{20 * math.log10(o):+.1f} dB"


@dataclass(frozen=True)
class Unlikely:
    """A strike closer after the previous one than its volume lands at (Reach.shortest_gap)."""

    robot: str
    strike: Strike
    gap: float  # s after the previous strike
    shortest: float  # s; math.inf: not even an isolated note of its volume lands
    join: bool = False

    def line(self, bar_offset: int = 0) -> str:
        where = " (the loop's join)" if self.join else ""
        after = f"{1e3 * self.gap:.0f} ms after the previous strike{where}" if math.isfinite(self.gap) else "alone"
        lands = (
            f"the model lands under half of those closer than {1e3 * self.shortest:.0f} ms"
            if math.isfinite(self.shortest)
            else "the model lands under half of them even alone"
        )
        at = f"  bar {self.strike.bar + bar_offset}, {self.strike.time:.3f} s, {self.robot}"
        return f"{at}: o {self.strike.volume:.2f}, {after}; {lands}"


def unlikely(p: Plan, reach: Reach, seconds: float, loop: bool) -> list[Unlikely]:
    """The strikes of the plan that the model is unlikely to land: closer than the shortest gap of their volume."""
    out = []
    previous = None
    for s in p.first:
        gap = math.inf if previous is None else s.time - previous.time
        shortest = reach.shortest_gap(s.volume)
        if shortest is not None and gap < shortest - 1e-6:
            out.append(Unlikely(p.arm.robot, s, gap, shortest))
        previous = s
    if loop and p.first and p.again:
        s, gap = p.again[0], seconds - p.first[-1].time + p.again[0].time
        shortest = reach.shortest_gap(s.volume)
        if shortest is not None and gap < shortest - 1e-6:
            out.append(Unlikely(p.arm.robot, s, gap, shortest, join=True))
    return out


# -- the robots --------------------------------------------------------------------------
def sender_id() -> str:
    """`play-<host>-<pid>`, in the characters a sender id may hold."""
    host = re.sub(r"[^A-Za-z0-9_.@-]", "-", socket.gethostname())[:40] or "host"
    return f"play-{host}-{os.getpid()}"


def _get(session: zenoh.Session, key: str, doc: dict | None, timeout: float = TIMEOUT) -> dict:
    """A get on `key`: the reply's document, or ClientError with the refusal or the silence."""
    payload = dumps(doc) if doc is not None else None
    try:
        replies = list(session.get(key, payload=payload, timeout=timeout))
    except zenoh.ZError as exc:
        raise ClientError(f"cannot ask {key}: {exc}") from None
    for reply in replies:
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        raise ClientError(f"{key}: {refusal(reply.err.payload.to_bytes())}")
    raise ClientError(f"no reply from {key} within {timeout:g} s")


def arm_of(session: zenoh.Session, robot: str) -> Arm:
    """The robot's rate and T_control from its status document."""
    status = _get(session, f"dtxd/{robot}/status", None)
    try:
        rate, steps = float(status["trained"]["control_rate"]), int(status["control"]["T_control"])
    except (KeyError, TypeError, ValueError):
        raise ClientError(f"dtxd/{robot}/status has no trained.control_rate and control.T_control") from None
    if not (math.isfinite(rate) and rate > 0 and steps > 0):
        raise ClientError(f"dtxd/{robot}/status: control rate {rate} and T_control {steps} cannot be played to")
    model = status.get("model") if isinstance(status.get("model"), dict) else {}
    return Arm(
        robot,
        rate,
        steps,
        mode=str(status.get("mode", "")),
        reason=str(status.get("reason", "")),
        controller=str(status.get("controller", "")),
        model_type=model.get("type") if isinstance(model.get("type"), str) else None,
        model_sha256=model.get("sha256") if isinstance(model.get("sha256"), str) else None,
    )


class ClockServer:
    """The queryable dtxd/clock/<sender>: this machine's wall time, for the daemons' NTP-style sync."""

    def __init__(self, session: zenoh.Session, sender: str) -> None:
        self.key = f"dtxd/clock/{sender}"
        self.answered = 0
        self._queryable = session.declare_queryable(self.key, self._answer, complete=True)

    def _answer(self, query: zenoh.Query) -> None:  # on a Zenoh thread: the time first
        now = time.time()
        try:
            query.reply(self.key, dumps({"time": now}))
            self.answered += 1
        finally:
            query.drop()

    def close(self) -> None:
        self._queryable.undeclare()


def sync(session: zenoh.Session, arm: Arm, sender: str) -> Arm:
    """The arm with its daemon's offset from this machine's clock (the daemon measures it: cmd/sync)."""
    doc = _get(session, f"dtxd/{arm.robot}/cmd/sync", {"sender": sender}, SYNC_TIMEOUT)
    try:
        offset, uncertainty = float(doc["offset"]), float(doc["uncertainty"])
    except (KeyError, TypeError, ValueError):
        raise ClientError(f"dtxd/{arm.robot}/cmd/sync replied no offset: {doc}") from None
    return dataclasses.replace(arm, offset=offset, uncertainty=uncertainty)


# -- playing -----------------------------------------------------------------------------
@dataclass
class Sent:
    at: float  # UNIX s on this machine's clock
    bar: int
    landed: bool = False


class Track:
    """One robot's side of the play: the hits to send, those sent, those landed."""

    def __init__(self, p: Plan, start: float, seconds: float, loop: bool) -> None:
        self.plan, self.arm = p, p.arm
        self._hits = timed(p, start, seconds, loop)
        self._next = next(self._hits, None)
        self.sent: list[Sent] = []
        self.other = 0  # hits heard that match no strike sent (another client's, the pattern's, a miss)
        self._events: collections.deque[float] = collections.deque(maxlen=4096)  # from the Zenoh thread
        self._unmatched = 0  # index into sent: the first not landed that a hit could still match

    @property
    def done(self) -> bool:
        return self._next is None

    @property
    def last_at(self) -> float:
        return self.sent[-1].at if self.sent else -math.inf

    def to_send(self, until: float) -> list[tuple[float, Strike]]:
        """The hits not sent yet whose time is before `until`, MAX_HITS at most."""
        out = []
        while self._next is not None and self._next[0] < until and len(out) < MAX_HITS:
            out.append(self._next)
            self._next = next(self._hits, None)
        return out

    def heard(self, sample: zenoh.Sample) -> None:  # on a Zenoh thread
        try:
            t = float(json.loads(sample.payload.to_bytes())["time"])
        except (ValueError, KeyError, TypeError):
            return
        self._events.append(t - self.arm.offset)

    def settle(self) -> None:
        """Match the hits heard to the hits sent: each to the nearest one not landed within +-1 tick."""
        reach = LANDED * self.arm.period
        while self._events:
            t = self._events.popleft()
            ats = [s.at for s in self.sent]
            i = bisect.bisect_left(ats, t - reach)
            near = [j for j in range(i, len(ats)) if ats[j] <= t + reach and not self.sent[j].landed]
            if near:
                self.sent[min(near, key=lambda j: abs(ats[j] - t))].landed = True
            else:
                self.other += 1

    @property
    def landed(self) -> int:
        return sum(s.landed for s in self.sent)

    def due(self, now: float) -> int:
        """Hits sent that could have landed by now (their reach has begun)."""
        reach = LANDED * self.arm.period
        return sum(s.at - reach < now for s in self.sent)


class Player:
    """The schedule loop over the robots' tracks, and the progress lines."""

    def __init__(
        self,
        session: zenoh.Session,
        plans: Sequence[Plan],
        score: Score,
        start: float,
        sender: str,
        loop: bool,
        bar_offset: int,
        out: Callable[[str], None],
    ) -> None:
        self.session, self.score, self.start, self.sender = session, score, start, sender
        self.loop, self.bar_offset, self.out = loop, bar_offset, out
        self.tracks = [Track(p, start, score.seconds, loop) for p in plans]
        self._decls = []
        self._gone: list[str] = []
        for track in self.tracks:
            key = f"dtxd/{track.arm.robot}"
            self._decls.append(session.declare_subscriber(f"{key}/event/hit", track.heard))
            self._decls.append(session.liveliness().declare_subscriber(f"{key}/alive", self._token))
        self._shown: tuple | None = None

    def _token(self, sample: zenoh.Sample) -> None:  # on a Zenoh thread
        if sample.kind == zenoh.SampleKind.DELETE:
            self._gone.append(str(sample.key_expr).split("/")[1])

    def run(self, stop: threading.Event | None = None) -> None:
        """Until every hit is sent and its time is past (or, with --loop, until stopped)."""
        while stop is None or not stop.is_set():
            now = time.time()
            if self._gone:
                raise ClientError(f"{self._gone[0]} went away (its liveliness token was withdrawn)")
            for track in self.tracks:
                self._send(track, now + AHEAD)
                track.settle()
            self._progress(now)
            if all(t.done for t in self.tracks):
                end = max(t.last_at + 2 * LANDED * t.arm.period for t in self.tracks) + 0.3
                if now > end:
                    break
            time.sleep(TURN)
        for track in self.tracks:
            track.settle()
        self._progress(time.time(), final=True)

    def _send(self, track: Track, until: float) -> None:
        while batch := track.to_send(until):
            hits = [{"volume": round(s.volume, 4), "at": round(at, 6)} for at, s in batch]
            doc = {"sender": self.sender, "hits": hits}
            if len(dumps(doc)) > MAX_PAYLOAD:  # never with 64 hits of this form; halves would do
                raise ClientError(f"a batch of {len(hits)} hits is over {MAX_PAYLOAD} bytes")
            _get(self.session, f"dtxd/{track.arm.robot}/cmd/target", doc)
            track.sent += [Sent(at, s.bar) for at, s in batch]

    def bar(self, now: float) -> int:
        """The bar playing now (of the file's numbering), 0 before the start."""
        if now < self.start:
            return 0
        t = (now - self.start) % self.score.seconds if self.loop else now - self.start
        return bisect.bisect_right(self.score.bar_starts, t) + self.bar_offset

    def _progress(self, now: float, final: bool = False) -> None:
        bar = self.bar(now)
        if final:
            for t in self.tracks:
                n, landed = len(t.sent), t.landed
                share = f" ({100 * landed / n:.0f} %)" if n else ""
                self.out(
                    f"{t.arm.robot}: {n} hits sent, {landed} landed within +-1 tick{share}, {t.other} other hits heard"
                )
            return
        shown = (int((now - self.start) // self.score.seconds) if self.loop else 0, bar)
        if bar == 0 or shown == self._shown:
            return
        self._shown = shown
        parts = " | ".join(f"{t.arm.robot} sent {len(t.sent)} landed {t.landed}/{t.due(now)}" for t in self.tracks)
        self.out(f"bar {bar} | {parts}")

    def clear(self) -> list[str]:
        """cmd/clear for this sender on each robot: what it removed, a line each (errors included)."""
        lines = []
        for track in self.tracks:
            robot = track.arm.robot
            try:
                doc = _get(self.session, f"dtxd/{robot}/cmd/clear", {"sender": self.sender})
                lines.append(f"{robot}: cleared {doc.get('cleared', 0)} hits of {self.sender}")
            except ClientError as exc:
                lines.append(f"{robot}: could not clear the hits of {self.sender}: {exc}")
        return lines

    def close(self) -> None:
        for decl in self._decls:
            decl.undeclare()


@dataclass(frozen=True)
class Options:
    path: Path
    robots: tuple[str, ...] = ()
    parts: tuple[str, ...] = ()
    loop: bool = False
    tempo: float = 1.0
    start: int = 1
    volume: str | None = None
    lead: float = DEFAULT_LEAD
    skip_unplayable: bool = False


@dataclass(frozen=True)
class Input:
    """What the command line and the file say, checked before any robot is asked."""

    score: Score
    parts: tuple[Part, ...]
    curve: VolumeCurve


def read_input(opts: Options) -> Input:
    """The score, the parts and the volumes; ScoreError naming the first thing wrong."""
    curve = parse_volume(opts.volume)
    parts = tuple(parse_part(p) for p in opts.parts)
    if not (math.isfinite(opts.lead) and 0 <= opts.lead <= MAX_LEAD):
        raise ScoreError(f"--lead must be 0..{MAX_LEAD:g} s, got {opts.lead}")
    score = read_score(opts.path, opts.tempo)
    if opts.start != 1:
        score = score.from_bar(opts.start)
        if not score.notes:
            raise ScoreError(f"{opts.path} has no notes from bar {opts.start} on")
    return Input(score, parts, curve)


def prepare(session: zenoh.Session, opts: Options, given: Input, out: Callable[[str], None]) -> list[Plan]:
    """Every check before anything is sent: the robots alive, their rates, the strikes they can play."""
    score, parts, curve = given.score, given.parts, given.curve
    robots = list(dict.fromkeys(opts.robots))
    if not robots and not parts:
        robots = [find_robot(session, None)]
    notes = assign(score, parts, robots)
    if not robots and (left := sum(not any(p.matches(n) for p in parts) for n in score.notes)):
        out(f"{left} notes match no --part and are not played (--robot R plays them on R)")
    living = set(alive(session))
    missing = [r for r in notes if r not in living]
    if missing:
        raise ClientError(f"not alive: {', '.join(missing)} (no liveliness token dtxd/<robot>/alive)")
    plans, reaches = [], []
    table = load_playability()
    for robot, mine in notes.items():
        arm = arm_of(session, robot)
        if arm.mode != "run":
            why = f" ({arm.reason})" if arm.reason else ""
            out(f"{robot} is in mode {arm.mode}{why}: its hits will not sound until it runs")
        reach = reach_of(arm, table)
        if opts.volume == MODEL_RANGE:
            out(reach.source)
        else:
            reach = dataclasses.replace(reach, curve=curve)
            if reach.loudest is not None and curve.high > reach.loudest + LEVEL_SLACK:
                given = f"--volume {opts.volume}" if opts.volume else f"the default map {curve.low:g}:{curve.high:g}"
                out(
                    f"{robot}: {given}: velocity 127 asks o {curve.high:g}, above the loudest strike its model "
                    f"lands (o {reach.loudest:.2f}; `--volume {MODEL_RANGE}` maps into its range)"
                )
        reaches.append(reach)
        plans.append(plan(arm, strikes(mine, arm.period, reach.curve), score.seconds, opts.loop))
    refused = [r for p in plans for r in p.refused]
    if refused:
        bar_offset = opts.start - 1
        lines = [r.line(bar_offset) for r in sorted(refused, key=lambda r: (r.strike.time, r.robot))]
        least = ", ".join(f"{p.arm.robot} {1e3 * TICKS_APART * p.arm.period:.0f} ms" for p in plans if p.refused)
        n = len(refused)
        what = f"{n} strike{'s' if n != 1 else ''} less than {TICKS_APART} ticks after the previous one ({least})"
        if not opts.skip_unplayable:
            raise Unplayable(f"{opts.path}: {what}: nothing was sent (--skip-unplayable drops them)", lines)
        for line in lines:
            out(line)
        out(f"skipping {what}")
    warn_unlikely(plans, reaches, score.seconds, opts.loop, opts.start - 1, out)
    return plans


def warn_unlikely(
    plans: Sequence[Plan], reaches: Sequence[Reach], seconds: float, loop: bool, bar_offset: int, out
) -> list[Unlikely]:
    """The strikes each robot's model is unlikely to land, a line each by bar and time, and a sum; nothing
    is refused for them."""
    found = [u for p, r in zip(plans, reaches, strict=True) for u in unlikely(p, r, seconds, loop)]
    if not found:
        return found
    for u in sorted(found, key=lambda u: (u.strike.time, u.robot)):
        out(u.line(bar_offset))
    n, strikes_in_all = len(found), sum(len(p.first) for p in plans)
    out(
        f"warning: {n} of {strikes_in_all} strike{'s' if strikes_in_all != 1 else ''} closer after the previous one "
        f"than their volume lands at on this model ({PLAYABILITY}); they are sent, and may not sound"
    )
    return found


def play(cfg: ZenohConfig, opts: Options, out: Callable[[str], None] | None = None) -> int:
    """`dtxd play`: 0 when the score was played, 130 on Ctrl-C; ScoreError or ClientError on bad input."""
    out = out or (lambda text: print(text, flush=True))
    sender = sender_id()
    given = read_input(opts)  # the file and the options first: they need no robot
    score = given.score
    with open_session(cfg) as session:
        plans = prepare(session, opts, given, out)
        clock = ClockServer(session, sender)
        try:
            for p in plans:
                p.arm = sync(session, p.arm, sender)
                out(f"{p.arm.robot}: clock {p.arm.offset:+.4f} s +-{p.arm.uncertainty:.4f} s from this machine's")
            lead = max(opts.lead, *(p.arm.horizon + HORIZON_MARGIN for p in plans))
            start = time.time() + lead
            counts = ", ".join(f"{p.arm.robot} {len(p.first)} strikes" for p in plans)
            loop = " (looping: Ctrl-C stops)" if opts.loop else ""
            out(
                f"playing {opts.path.name}: {len(score.bar_starts)} bars, {score.seconds:.1f} s, {counts}; "
                f"start at {start:.6f} (in {lead:.1f} s) as {sender}{loop}"
            )
            player = Player(session, plans, score, start, sender, opts.loop, opts.start - 1, out)
            try:
                player.run()
            except KeyboardInterrupt:
                out("interrupted: clearing what this play scheduled")
                for line in player.clear():
                    out(line)
                return 130
            except ClientError:
                for line in player.clear():
                    out(line)
                raise
            finally:
                player.close()
        finally:
            clock.close()
    return 0


def main(cfg: ZenohConfig, opts: Options) -> int:
    """The command line's entry: the exit code; an unplayable score lists its strikes on stderr."""
    try:
        return play(cfg, opts)
    except Unplayable as exc:
        for line in exc.lines:
            print(line, file=sys.stderr)
        print(f"dtxd: error: {exc}", file=sys.stderr)
        return exc.exit_code
