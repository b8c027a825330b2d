"""`dtxd play` (issue 26): bad input gets one line and sends nothing; what cannot be played is listed first;
Ctrl-C clears this play's hits and no one else's.

One daemon on the twin, in this process, with the pattern off and without the camera twin (the
shipped 1- needs no image); the scores are written with mido.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mido
import numpy as np
import pytest
import zenoh

from dtxd.cli import main
from dtxd.clients.client import request
from dtxd.clients.play import Arm, Part, assign, parse_part, plan, strikes
from dtxd.clients.score import Note, ScoreError, VolumeCurve, read_score
from dtxd.config import Config, DaemonConfig, ZenohConfig
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.drivers.d435_config import D435Config
from dtxd.experiments.metrics import match
from dtxd.transport import session_config
from tests.support import cores
from tests.support.loopback import free_port, wait_for

PORT = free_port()
ZCFG = ZenohConfig(listen=(f"tcp/127.0.0.1:{PORT}",))
TPB = 480  # ticks per quarter note; 120 bpm: a quarter is 0.5 s, a bar 2 s
EX_DATAERR, EX_UNAVAILABLE = 65, 69


def _midi(path: Path, tracks: dict[str, list[tuple[float, int, int]]]) -> Path:
    """A type-1 file at 120 bpm: each track's (beat, note, velocity), beats in quarters from the start."""
    mid = mido.MidiFile(ticks_per_beat=TPB)
    mid.tracks.append(mido.MidiTrack([mido.MetaMessage("set_tempo", tempo=500_000, time=0)]))
    for name, notes in tracks.items():
        track, now = [mido.MetaMessage("track_name", name=name, time=0)], 0
        for beat, note, velocity in sorted(notes):
            at = round(beat * TPB)
            track.append(mido.Message("note_on", channel=9, note=note, velocity=velocity, time=at - now))
            track.append(mido.Message("note_on", channel=9, note=note, velocity=0, time=0))
            now = at
        mid.tracks.append(mido.MidiTrack(track))
    mid.save(str(path))
    return path


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    cfg = dataclasses.replace(
        Config(), daemon=DaemonConfig(pattern="off", state_dir=str(state)), zenoh=ZCFG, d435=D435Config(enabled=False)
    )
    with running_in_thread(Daemon(cfg, sim=True, seed=2)) as d:
        yield d


@pytest.fixture(scope="module")
def cli(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "dtxd.toml"
    path.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n')
    return path


def _untouched(daemon: Daemon):
    """A check that the daemon got nothing since: no command handled, nothing pending, no sender synced."""
    accepted, senders = daemon.bridge.accepted, set(daemon.clocks.status()["senders"])

    def check() -> None:
        assert daemon.bridge.accepted == accepted
        assert daemon.status()["pending_targets"] == 0
        assert set(daemon.clocks.status()["senders"]) == senders

    return check


def _text(path: Path) -> Path:
    path.write_text("MThd? no, a shopping list")
    return path


BAD = {
    "not a MIDI file": (_text, [], EX_DATAERR, "is not a Standard"),
    "no notes": (lambda p: _midi(p, {"empty": []}), [], EX_DATAERR, "has no notes"),
    "volume above 2": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--volume", "0.5:2.5"], EX_DATAERR, "--volume"),
    "volume not LOW:HIGH": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--volume", "loud"], EX_DATAERR, "LOW:HIGH"),
    "volume zero": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--volume", "0:1"], EX_DATAERR, "0 < LOW"),
    "a bar past the end": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--start", "9"], EX_DATAERR, "--start 9"),
    "tempo zero": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--tempo", "0"], EX_DATAERR, "--tempo"),
    "a robot not alive": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--robot", "ghost"], EX_UNAVAILABLE, "ghost"),
    "a part of no note": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--part", "#7:sim"], EX_DATAERR, "takes no"),
    "a part of no robot": (lambda p: _midi(p, {"d": [(0, 36, 90)]}), ["--part", "snare"], EX_DATAERR, "KEY:ROBOT"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_gets_one_line_and_sends_nothing(case: str, daemon, cli: Path, tmp_path: Path, capsys) -> None:
    write, extra, code, named = BAD[case]
    path = write(tmp_path / "score.mid")
    untouched = _untouched(daemon)
    assert main(["play", str(path), "--config", str(cli), *extra]) == code
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("dtxd: error: ")]
    assert len(lines) == 1 and named in lines[0], err
    untouched()


def test_notes_faster_than_the_arm_are_listed_before_the_start_and_nothing_is_sent(
    daemon, cli: Path, tmp_path: Path, capsys
) -> None:
    # 15 Hz: a strike needs 2 ticks (133 ms) after the previous one. A 16th-note pair (125 ms), and a
    # flam within half a tick (20 ms: one strike, the louder), and a roll in bar 2 at 100 ms.
    notes = [(0, 36, 90), (0.25, 36, 90), (2, 36, 60), (2.04, 38, 100)] + [(4 + 0.2 * i, 38, 80) for i in range(3)]
    path = _midi(tmp_path / "fast.mid", {"drums": notes})
    untouched = _untouched(daemon)
    assert main(["play", str(path), "--config", str(cli)]) == EX_DATAERR
    err = capsys.readouterr().err.splitlines()
    listed = [x.strip() for x in err if x.startswith("  bar")]
    assert listed == [
        "bar 1, 0.125 s, sim: 125 ms after the previous strike",
        "bar 2, 2.100 s, sim: 100 ms after the previous strike",
    ], err
    [line] = [x for x in err if x.startswith("dtxd: error: ")]
    assert "2 strikes less than 2 ticks after the previous one (sim 133 ms)" in line
    assert "nothing was sent (--skip-unplayable drops them)" in line
    untouched()


@pytest.mark.slow
def test_skip_unplayable_drops_them_says_so_and_plays_the_rest(daemon, cli: Path, tmp_path: Path, capsys) -> None:
    notes = [(0, 36, 70), (0.25, 36, 70), (4, 36, 70)]  # 0 s, 0.125 s (dropped), 2 s
    path = _midi(tmp_path / "fast.mid", {"drums": notes})
    hits = daemon.counters["hits"]
    assert main(["play", str(path), "--config", str(cli), "--skip-unplayable", "--lead", "0"]) == 0
    out = capsys.readouterr().out
    assert "bar 1, 0.125 s, sim: 125 ms after the previous strike" in out
    assert "skipping 1 strike less than 2 ticks after the previous one" in out
    assert "sim: 2 hits sent" in out, out
    assert daemon.counters["hits"] - hits >= 1  # on a loaded machine one may miss; none is asked twice
    assert any(s.startswith("play-") and s.endswith(f"-{os.getpid()}") for s in daemon.clocks.status()["senders"])


@pytest.mark.slow
def test_ctrl_c_clears_what_this_play_scheduled_and_nothing_else(daemon, cli: Path, tmp_path: Path) -> None:
    path = _midi(tmp_path / "long.mid", {"drums": [(4 * k, 36, 70) for k in range(10)]})  # 20 s, a hit a bar
    request(ZCFG, "sim", "cmd/target", {"sender": "someone-else", "volume": 1.0, "in": 300.0})
    log = tmp_path / "play.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dtxd.cli", "play", str(path), "--config", str(cli)],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:

        def scheduled() -> set[str]:
            return {t.sender for t in daemon.timeline.pending(time.monotonic())}

        assert wait_for(lambda: any(s.startswith("play-") for s in scheduled()), 30), log.read_text()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 130, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert "interrupted: clearing what this play scheduled" in text
    cleared = re.search(r"sim: cleared (\d+) hits of play-", text)
    assert cleared and int(cleared[1]) >= 1, text
    assert scheduled() == {"someone-else"}  # the other client's hit stays
    request(ZCFG, "sim", "cmd/clear", {"sender": "someone-else"})


# -- the mapping, without a daemon --------------------------------------------------------
def _note(t: float, track: int = 1, note: int = 36, velocity: int = 64, name: str = "drums") -> Note:
    return Note(t, 1 + int(t // 2), track, name, 9, note, velocity)


def test_a_part_picks_by_track_index_note_number_or_track_name() -> None:
    notes = [_note(0, 1, 36, name="kick"), _note(1, 2, 38, name="snare"), _note(2, 2, 42, name="snare")]
    assert [n for n in notes if parse_part("#1:arm1").matches(n)] == notes[:1]
    assert [n for n in notes if parse_part("42:arm1").matches(n)] == notes[2:]
    assert [n for n in notes if parse_part("snare:arm2").matches(n)] == notes[1:]
    assert parse_part("hi:hat:arm2") == Part("hi:hat", "arm2")  # the robot is after the last colon
    for bad in ("#x:arm1", "300:arm1", "snare:", "snare:arm*"):
        with pytest.raises(ScoreError):
            parse_part(bad)


def test_notes_go_to_their_parts_and_the_rest_to_every_robot(tmp_path: Path) -> None:
    path = _midi(tmp_path / "duo.mid", {"kick": [(0, 36, 90), (2, 36, 90)], "snare": [(1, 38, 90)]})
    score = read_score(path)
    got = assign(score, [parse_part("kick:arm1")], ["arm2", "arm3"])
    assert [n.time for n in got["arm1"]] == [0.0, 1.0]
    assert [n.time for n in got["arm2"]] == [0.5] and [n.time for n in got["arm3"]] == [0.5]
    both = assign(score, [], ["arm1", "arm2"])
    assert len(both["arm1"]) == len(both["arm2"]) == 3


def test_notes_within_half_a_tick_are_one_strike_the_louder() -> None:
    arm = Arm("sim", 15.0, 8)
    got = strikes([_note(0.0, velocity=40), _note(0.03, velocity=127), _note(0.5)], arm.period, VolumeCurve())
    assert [(s.time, s.volume, s.notes) for s in got] == [(0.03, pytest.approx(1.6), 2), (0.5, pytest.approx(1.0), 1)]


def test_a_loop_checks_the_join_of_its_rounds() -> None:
    arm = Arm("sim", 15.0, 8)
    ss = strikes([_note(0.0), _note(1.0), _note(1.95)], arm.period, VolumeCurve())
    tight = plan(arm, ss, seconds=2.0, loop=True)  # 1.95 s -> the next round's 0 s is 50 ms later
    assert [r.join for r in tight.refused] == [True] and [s.time for s in tight.again] == [1.0, 1.95]
    assert [s.time for s in tight.first] == [0.0, 1.0, 1.95]
    assert not plan(arm, ss, seconds=2.0, loop=False).refused


def _f1(ticks: list[tuple[int, float]], hits: list[tuple[int, float]], times: list[float]) -> float:
    """F1 of the hits on the ticks nearest to `times`, within +-1 tick, as `dtxd eval` scores (hits in reach only)."""
    grid = np.array(ticks)
    wanted = [int(grid[np.argmin(np.abs(grid[:, 1] - t)), 0]) for t in times]
    got = [k for k, t in hits if times[0] - 1.0 < t < times[-1] + 1.0]
    pairs = match(np.array(wanted), np.array(got), tolerance=1)
    precision, recall = len(pairs) / max(1, len(got)), len(pairs) / len(wanted)
    return 2 * precision * recall / (precision + recall) if pairs else 0.0


@pytest.mark.slow
@pytest.mark.cores(2)  # the daemon and `dtxd play`: at most one real-time test beside them
def test_play_lands_as_the_same_targets_sent_with_dtxd_target(daemon, cli: Path, tmp_path: Path) -> None:
    notes = [(4 * k + (2 if k % 2 else 0), 36, 70) for k in range(7)]  # 7 notes, 3 s and 1 s apart: 12 s
    path = _midi(tmp_path / "one.mid", {"drums": notes})
    beats = [b * 0.5 for b, _, _ in notes]
    ticks: list[tuple[int, float]] = []
    hits: list[tuple[int, float]] = []
    # No batch test beside it: under their load the arm rebounds onto the head (docs/results/diary.md).
    with cores.quiet(), zenoh.open(session_config(ZCFG, client=True)) as s:
        s.declare_subscriber("dtxd/sim/control", lambda m: ticks.append(_tick(m)))
        s.declare_subscriber("dtxd/sim/event/hit", lambda m: hits.append(_tick(m)))
        # In a process of its own, as a user runs it: in this one its sending loop would share
        # the GIL with the daemon's control loop, which no real play does.
        cmd = [sys.executable, "-m", "dtxd.cli", "play", str(path), "--config", str(cli)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr[-2000:]
        played = float(re.search(r"start at (\d+\.\d+)", done.stdout)[1])
        by_play = _f1(ticks, hits, [played + t for t in beats])
        # The same hits, one `dtxd target --at` each, all sent before the first is due.
        sent = time.time() + 2.0
        volume = VolumeCurve()(70)
        for t in beats:
            assert main(["target", "--volume", str(volume), "--at", f"{sent + t:.6f}", "--config", str(cli)]) == 0
        assert wait_for(lambda: ticks[-1][1] > sent + beats[-1] + 1.0, 30)
        by_target = _f1(ticks, hits, [sent + t for t in beats])
    print(f"one arm: F1 {by_play:.2f} by dtxd play, {by_target:.2f} by dtxd target")
    heard = {
        name: [round(t - t0, 2) for _, t in hits if -1 < t - t0 < beats[-1] + 1]
        for name, t0 in (("play", played), ("target", sent))
    }
    # No worse than by hand (one note of 7 is 0.07 to 0.14 of F1: a loaded machine's overrun may cost one).
    assert by_play >= by_target - 0.15 and max(by_play, by_target) >= 0.8, (by_play, by_target, beats, heard)


def _tick(sample) -> tuple[int, float]:
    doc = json.loads(sample.payload.to_bytes())
    return doc["tick"], doc["time"]
