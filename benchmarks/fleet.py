"""Two arms, one score, over a Zenoh router: the rig and its analysis, for tests/test_fleet.py and ensemble_timing.

`dtxd router` and one `dtxd run --sim` daemon per robot as its clients on loopback, each twin
clock shifted by its injected offset (`--clock-offset`). The score has two parts written with
mido at 120 bpm: `left` on beat 1 of every bar, `right` on beat 1 of the odd bars (together
with left) and on beat 2 of the even bars (alone).

The daemons run without the camera twin (`[d435] enabled = false`): the shipped default model
(type 1-) needs no image, and two daemons with their cameras do not fit beside the player on a
2-core machine (the servo twin's replies come late and the bus errs).

The hits are taken from the daemons' own telemetry (`event/hit`, and `control` for the tick
grid), their times brought back onto this machine's clock with the injected offsets, not the
measured ones: what is judged is that the measured ones did their job.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import mido
import numpy as np
import zenoh

from benchmarks.loopback import free_port, listening, wait_for
from dtxd.clients.client import status_all
from dtxd.config import ZenohConfig
from dtxd.experiments.metrics import match
from dtxd.transport import session_config

RATE = 15.0  # Hz: the shipped model's control rate
PERIOD = 1 / RATE
OFFSETS = {"arm1": 0.0, "arm2": 0.3}  # s: the twin clocks' injected offsets
PARTS = {"arm1": "left", "arm2": "right"}
TPB = 480
BEAT = 0.5  # s at 120 bpm


def write_score(path: Path, bars: int) -> dict[str, list[float]]:
    """The two-part file; each part's note times, in s from the start."""
    beats = {"left": [4 * k for k in range(bars)], "right": [4 * k + (1 if k % 2 else 0) for k in range(bars)]}
    mid = mido.MidiFile(ticks_per_beat=TPB)
    conductor = [mido.MetaMessage("set_tempo", tempo=500_000, time=0)]
    conductor.append(mido.MetaMessage("time_signature", numerator=4, denominator=4, time=0))
    mid.tracks.append(mido.MidiTrack(conductor))
    for name, note in (("left", 36), ("right", 38)):
        track, now = [mido.MetaMessage("track_name", name=name, time=0)], 0
        for b in beats[name]:
            track.append(mido.Message("note_on", channel=9, note=note, velocity=70, time=b * TPB - now))
            track.append(mido.Message("note_on", channel=9, note=note, velocity=0, time=TPB // 4))
            now = b * TPB + TPB // 4
        mid.tracks.append(mido.MidiTrack(track))
    mid.save(str(path))
    return {name: [b * BEAT for b in bs] for name, bs in beats.items()}


class Telemetry:
    """Every hit and control tick of the robots, on this machine's clock (the injected offsets taken out)."""

    def __init__(self, session: zenoh.Session, robots: list[str]) -> None:
        self.hits = {r: [] for r in robots}  # (tick, time)
        self.ticks = {r: [] for r in robots}  # (tick, time, target[0], overruns)
        self._subs = []
        for r in robots:
            self._subs.append(session.declare_subscriber(f"dtxd/{r}/event/hit", self._on(r, self.hits)))
            self._subs.append(session.declare_subscriber(f"dtxd/{r}/control", self._on(r, self.ticks)))

    @staticmethod
    def _on(robot: str, into: dict):
        def callback(sample: zenoh.Sample) -> None:
            doc = json.loads(sample.payload.to_bytes())
            t = doc["time"] - OFFSETS[robot]
            if "target" in doc:
                into[robot].append((doc["tick"], t, doc["target"][0], doc["overruns"]))
            else:
                into[robot].append((doc["tick"], t))

        return callback

    def tick_at(self, robot: str, t: float) -> int:
        """The tick of `robot` nearest to time t (this machine's clock)."""
        ticks = np.array([(k, s) for k, s, _, _ in self.ticks[robot]])
        return int(ticks[np.argmin(np.abs(ticks[:, 1] - t)), 0])

    def targeted(self, robot: str) -> list[int]:
        """The ticks the daemon put a target on (the first of the previous tick's horizon)."""
        return sorted(k + 1 for k, _, first, _ in self.ticks[robot] if first > 0)

    def overruns(self, robot: str, since: float, until: float) -> int:
        """Periods the daemon's control missed between two times (a loaded machine's)."""
        counts = [n for _, t, _, n in self.ticks[robot] if since <= t <= until]
        return counts[-1] - counts[0] if counts else 0


@dataclass
class Fleet:
    """A running router and its daemons: the CLI's config file, the client config, a session, the logs."""

    cli: Path
    zenoh: ZenohConfig
    session: zenoh.Session
    logs: dict[str, Path] = field(default_factory=dict)


def _all_running(zcfg: ZenohConfig, n: int) -> bool:
    """Every daemon in mode run, its clock answered (a new client's first query may beat its route)."""
    rows = []
    with contextlib.suppress(Exception):
        rows = status_all(zcfg)
    return len(rows) == n and all(r.get("mode") == "run" and "offset" in r for r in rows)


@contextlib.contextmanager
def running_fleet(folder: Path, offsets: dict[str, float] = OFFSETS) -> Iterator[Fleet]:
    """`dtxd router` and a `dtxd run --sim` per robot (its twin clock shifted), all in mode run."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh_section = f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
    (folder / "cli.toml").write_text(zenoh_section)
    procs, logs = [], {}
    with contextlib.ExitStack() as stack:
        logs["router"] = folder / "router.log"
        argv = [sys.executable, "-m", "dtxd.cli", "router", "--listen", endpoint]
        procs.append(subprocess.Popen(argv, stderr=stack.enter_context(logs["router"].open("w"))))
        try:
            if not wait_for(lambda: listening(port), 20):
                raise RuntimeError(f"the router did not listen: {logs['router'].read_text()}")
            for robot, offset in offsets.items():
                cfg = folder / f"{robot}.toml"
                cfg.write_text(
                    f'[robot]\nid = "{robot}"\n[daemon]\npattern = "off"\nstate_dir = "{folder / "state"}"\n'
                    f"[d435]\nenabled = false\n{zenoh_section}"
                )
                logs[robot] = folder / f"{robot}.log"
                argv = [sys.executable, "-m", "dtxd.cli", "run", "--sim", "--config", str(cfg)]
                argv += ["--clock-offset", str(offset)] if offset else []
                procs.append(subprocess.Popen(argv, stderr=stack.enter_context(logs[robot].open("w"))))
            zcfg = ZenohConfig(mode="client", connect=(endpoint,))
            with zenoh.open(session_config(zcfg, client=True)) as s:
                if not wait_for(lambda: _all_running(zcfg, len(offsets)), 120, every=0.5):  # 8 clock queries a poll
                    raise RuntimeError("\n".join(f"{n}: {p.read_text()[-1500:]}" for n, p in logs.items()))
                yield Fleet(folder / "cli.toml", zcfg, s, logs)
        finally:
            _stop(procs)


def _stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM the daemons, then the router; SIGKILL what outlives 30 s."""
    for proc in reversed(procs):
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


@dataclass
class Play:
    """One `dtxd play` of the two-part score on the fleet, and what the daemons did meanwhile."""

    parts: dict[str, list[float]]  # part -> note times from the start, s
    start: float  # this machine's UNIX s of the score's start
    synced: dict[str, float]  # robot -> the clock offset the play printed
    stdout: str
    seen: Telemetry
    bars: int

    @property
    def window(self) -> tuple[float, float]:
        """The times of the play's hits."""
        return self.start - 1.0, self.start + 2 * self.bars + 0.5


def play(fleet: Fleet, folder: Path, bars: int) -> Play:
    """Play the two-part score, left on arm1 and right on arm2, and wait for the last note's reach."""
    parts = write_score(folder / "duo.mid", bars)
    seen = Telemetry(fleet.session, list(OFFSETS))
    argv = [sys.executable, "-m", "dtxd.cli", "play", str(folder / "duo.mid"), "--config", str(fleet.cli)]
    argv += [a for robot, part in PARTS.items() for a in ("--part", f"{part}:{robot}")]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120 + 2 * bars)
    if done.returncode != 0:
        raise RuntimeError(f"dtxd play exited {done.returncode}: {done.stdout}{done.stderr}")
    start = float(re.search(r"start at (\d+\.\d+)", done.stdout)[1])
    synced = {m[1]: float(m[2]) for m in re.finditer(r"(arm\d): clock ([-+]\d+\.\d+) s", done.stdout)}
    reach = start + 2 * bars + 1.0
    if not wait_for(lambda: all(seen.ticks[r] and seen.ticks[r][-1][1] > reach for r in OFFSETS), 10):
        raise RuntimeError(f"the daemons' ticks stopped before the last note's reach: {done.stdout}")
    return Play(parts, start, synced, done.stdout, seen, bars)


@dataclass
class PartResult:
    """How one arm played its part: F1 within +-1 tick, and each landed note's onset time."""

    f1: float
    precision: float
    recall: float
    hits: int
    landed: dict[float, float]  # note time in the score -> onset time (this machine's clock)


def part_result(p: Play, robot: str) -> PartResult:
    """The arm's onsets matched to its own part's notes, within +-1 tick."""
    notes = [p.start + t for t in p.parts[PARTS[robot]]]
    wanted = [p.seen.tick_at(robot, t) for t in notes]
    window = p.window
    hits = [(k, t) for k, t in p.seen.hits[robot] if window[0] < t < window[1]]
    pairs = match(np.array(wanted), np.array([k for k, _ in hits]), tolerance=1)
    precision, recall = len(pairs) / max(1, len(hits)), len(pairs) / len(wanted)
    f1 = 2 * precision * recall / (precision + recall) if pairs else 0.0
    by_tick, note_of = dict(hits), dict(zip(wanted, p.parts[PARTS[robot]], strict=True))
    return PartResult(f1, precision, recall, len(hits), {note_of[w]: by_tick[h] for w, h in pairs})


def spread(results: dict[str, PartResult]) -> list[float]:
    """arm2's onset minus arm1's, s, for each note both parts have and both arms landed."""
    a, b = results["arm1"].landed, results["arm2"].landed
    return [b[t] - a[t] for t in sorted(set(a) & set(b))]
