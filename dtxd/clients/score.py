"""A drum score from a Standard MIDI File: each note's time (the tempo map applied), bar, track and volume.

The score knows nothing of robots: `dtxd.clients.play` maps its notes onto them. Times are
seconds from the score's start at `tempo` x the file's own tempo; bars follow the file's time
signatures (4/4 where it has none).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from pathlib import Path

DEFAULT_TEMPO = 500_000  # us per quarter note: 120 bpm, the MIDI default


class ScoreError(ValueError):
    """A file that is not a playable score; the message names the file and the problem."""


@dataclass(frozen=True)
class Note:
    """One note-on of the score."""

    time: float  # s from the start, at the tempo asked for
    bar: int  # 1-based
    track: int  # index in the file
    track_name: str
    channel: int  # 0-based (9: General MIDI drums)
    note: int  # MIDI note number
    velocity: int  # 1..127


@dataclass(frozen=True)
class VolumeCurve:
    """MIDI velocity onto the task state o the arm plays: o = low + (high - low) * ((v - 1) / 126) ** gamma."""

    low: float = 0.4  # o of velocity 1: a soft note the arm still lands (the ghost notes of docs/experiments.md)
    high: float = 1.6  # o of velocity 127: a firm strike, short of the targets' ceiling of 2
    gamma: float = 1.0  # 1: linear in velocity

    def __post_init__(self) -> None:
        if not (0 < self.low <= self.high <= 2.0) or not (math.isfinite(self.gamma) and self.gamma > 0):
            raise ScoreError(f"volumes must be 0 < low <= high <= 2 and gamma > 0, got {self.low}:{self.high}")

    def __call__(self, velocity: int) -> float:
        return self.low + (self.high - self.low) * ((velocity - 1) / 126) ** self.gamma


@dataclass(frozen=True)
class Score:
    """The notes of a file in time order, and its length."""

    path: Path
    notes: tuple[Note, ...]
    seconds: float  # the end of the last bar that holds a note
    bar_starts: tuple[float, ...]  # s at which each bar starts (bar k at index k - 1)

    def from_bar(self, bar: int) -> Score:
        """The score from the start of `bar` on, its times shifted to start at 0."""
        if not 1 <= bar <= len(self.bar_starts):
            raise ScoreError(f"{self.path}: --start {bar} is not a bar of the score (1..{len(self.bar_starts)})")
        t0 = self.bar_starts[bar - 1]
        notes = tuple(_shift(n, -t0, bar - 1) for n in self.notes if n.time >= t0 - 1e-9)
        starts = tuple(s - t0 for s in self.bar_starts[bar - 1 :])
        return Score(self.path, notes, self.seconds - t0, starts)


def _shift(n: Note, dt: float, bars: int) -> Note:
    return Note(n.time + dt, n.bar - bars, n.track, n.track_name, n.channel, n.note, n.velocity)


class _TempoMap:
    """Ticks to seconds through every tempo change of the file (they sit in track 0 of a type-1 file)."""

    def __init__(self, changes: list[tuple[int, int]], ticks_per_beat: int, factor: float) -> None:
        changes = sorted(changes) if changes and changes[0][0] == 0 else [(0, DEFAULT_TEMPO), *sorted(changes)]
        self.ticks, self.seconds, self.tempos = [], [], []
        t = 0.0
        for i, (tick, tempo) in enumerate(changes):
            if i:
                t += (tick - self.ticks[-1]) * self.tempos[-1] / ticks_per_beat / 1e6
            self.ticks.append(tick)
            self.seconds.append(t)
            self.tempos.append(tempo)
        self.tpb, self.factor = ticks_per_beat, factor

    def __call__(self, tick: int) -> float:
        i = bisect.bisect_right(self.ticks, tick) - 1
        return (self.seconds[i] + (tick - self.ticks[i]) * self.tempos[i] / self.tpb / 1e6) / self.factor


def _open(path: Path):
    import mido  # the [midi] extra

    try:
        return mido.MidiFile(str(path))
    except FileNotFoundError:
        raise ScoreError(f"{path}: no such file") from None
    except (OSError, EOFError, ValueError, KeyError, IndexError) as exc:
        raise ScoreError(f"{path} is not a Standard MIDI File: {exc}") from None


def _bar_lines(signatures: list[tuple[int, int, int]], tpb: int, last_note: int) -> list[int]:
    """The tick of each bar line through the time signatures (tick, numerator, denominator), up to the
    end of the bar that holds the last note: bar k starts at line k - 1."""
    sigs = sorted(signatures) if signatures and signatures[0][0] == 0 else [(0, 4, 4), *sorted(signatures)]
    lines, tick = [], 0
    for i, (at, num, den) in enumerate(sigs):
        until = sigs[i + 1][0] if i + 1 < len(sigs) else last_note + 1
        tick = max(tick, at)
        while tick < until:
            lines.append(tick)
            tick += tpb * 4 * num // den
    return [*lines, tick]


def read_score(path: Path, tempo: float = 1.0) -> Score:
    """The notes of a MIDI file at `tempo` x its own speed; ScoreError names what is wrong."""
    if not (math.isfinite(tempo) and 0.1 <= tempo <= 10):
        raise ScoreError(f"--tempo must be a factor in 0.1..10, got {tempo}")
    mid = _open(path)
    tempos, signatures, raw = [], [], []
    for index, track in enumerate(mid.tracks):
        tick, name = 0, track.name or f"track {index}"
        for msg in track:
            tick += msg.time
            if msg.type == "set_tempo":
                tempos.append((tick, msg.tempo))
            elif msg.type == "time_signature":
                signatures.append((tick, msg.numerator, msg.denominator))
            elif msg.type == "note_on" and msg.velocity > 0:  # velocity 0 is a note-off
                raw.append((tick, index, name, msg.channel, msg.note, msg.velocity))
    if not raw:
        raise ScoreError(f"{path} has no notes")
    to_s = _TempoMap(tempos, mid.ticks_per_beat, tempo)
    lines = _bar_lines(signatures, mid.ticks_per_beat, max(r[0] for r in raw))
    notes = [Note(to_s(t), bisect.bisect_right(lines, t), i, name, ch, n, v) for t, i, name, ch, n, v in raw]
    notes.sort(key=lambda n: (n.time, n.track, n.note))
    return Score(Path(path), tuple(notes), to_s(lines[-1]), tuple(to_s(t) for t in lines[:-1]))
