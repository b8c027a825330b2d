"""Write the score suite of `./dev bench scores`: six drum scores for one arm, 30-60 s each.

    ./dev python docs/scores/make_scores.py   # rewrites docs/scores/*.mid, the same bytes each time

Written for dtxd (README.md here). Each score is a type-1 MIDI file on the General MIDI drum
channel: track 0 holds the tempo and the time signature, then one named track per voice (kick
and snare, don and ka, ...), which `--part` can pick apart. Every voice is merged onto the one
arm by default. The times sit exactly on the grid; the velocities carry a small fixed
"humanising" jitter (a seeded generator, so the files are reproducible to the byte).

Gaps: the arm's control ticks are 1/15 s, and `dtxd play` refuses a strike less than 2 ticks
(133 ms) after the one before. A rock beat's notes are 0.25-1 s apart; the fills and rolls here
go down to 0.17-0.2 s, nothing closer.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path

import mido

HERE = Path(__file__).resolve().parent
TPB = 480  # ticks per quarter note
DRUMS = 9  # the General MIDI drum channel (channel 10)
KICK, SNARE, DON, KA = 36, 38, 47, 37  # kick, snare; taiko as low-mid tom (don) and side stick (ka)


@dataclass
class Score:
    """A score being written: its tempo, metre, and (beat, voice, note, velocity) events."""

    name: str
    bpm: float
    title: str
    beats_per_bar: int = 4
    events: list[tuple[float, str, int, int]] = field(default_factory=list)
    rng: random.Random = field(default_factory=lambda: random.Random(0))

    def hit(self, bar: int, beat: float, voice: str, note: int, velocity: float, jitter: int = 3) -> None:
        """A note at `beat` (quarter notes, from 0) of 0-based `bar`, its velocity jittered by +-jitter."""
        v = round(velocity) + self.rng.randint(-jitter, jitter)
        self.events.append((bar * self.beats_per_bar + beat, voice, note, max(1, min(127, v))))

    def save(self, folder: Path = HERE) -> Path:
        mid = mido.MidiFile(type=1, ticks_per_beat=TPB)
        meta = mido.MidiTrack()
        meta.append(mido.MetaMessage("track_name", name=self.title, time=0))
        meta.append(mido.MetaMessage("set_tempo", tempo=mido.bpm2tempo(self.bpm), time=0))
        meta.append(mido.MetaMessage("time_signature", numerator=self.beats_per_bar, denominator=4, time=0))
        meta.append(mido.MetaMessage("end_of_track", time=0))
        mid.tracks.append(meta)
        for voice in dict.fromkeys(v for _, v, _, _ in self.events):
            track = mido.MidiTrack()
            track.append(mido.MetaMessage("track_name", name=voice, time=0))
            messages = []
            for beat, v, note, velocity in self.events:
                if v == voice:
                    on = round(beat * TPB)
                    messages += [(on, 1, note, velocity), (on + TPB // 16, 0, note, 0)]  # a 64th-note long
            now = 0
            for tick, is_on, note, velocity in sorted(messages, key=lambda m: (m[0], m[1])):
                kind = "note_on" if is_on else "note_off"
                track.append(mido.Message(kind, channel=DRUMS, note=note, velocity=velocity, time=tick - now))
                now = tick
            track.append(mido.MetaMessage("end_of_track", time=0))
            mid.tracks.append(track)
        path = folder / f"{self.name}.mid"
        mid.save(str(path))
        return path


def rock() -> Score:
    """A rock beat at 100 bpm, kick and snare (118-127, as a real one), 8th notes at the closest (0.3 s)."""
    s = Score("rock", 100, "rock beat: kick and snare")
    for bar in range(16):
        kicks = [0, 2, 2.5] if bar % 4 != 3 else [0, 0.5, 2, 2.5]
        snares = [1, 3] if bar % 4 != 3 else [1, 3, 3.5]  # a pickup into the next phrase
        for b in kicks:
            s.hit(bar, b, "kick", KICK, 117)
        for b in snares:
            s.hit(bar, b, "snare", SNARE, 123)
    return s


def funk() -> Score:
    """A funk groove at 88 bpm on 16ths: loud kick and backbeat, ghost notes (velocity ~30) between them."""
    s = Score("funk", 88, "funk groove with ghost notes")
    for bar in range(14):
        drag = bar % 2 == 1  # every second bar a ghost right before the backbeat of 3 (a 16th: 0.17 s)
        for b in (0, 1.5, 2.5):
            s.hit(bar, b, "kick", KICK, 112)
        for b in (1, 3):
            s.hit(bar, b, "snare", SNARE, 122)
        ghosts = [0.5, 2.0, 3.5] + ([2.75] if drag else [])
        for b in ghosts:
            s.hit(bar, b, "ghost", SNARE, 30, jitter=4)
    return s


def wadaiko() -> Score:
    """Wadaiko at 100 bpm: don (the head, loud) and ka (the rim, soft), with don-doro rolls (0.2 s apart)."""
    s = Score("wadaiko", 100, "wadaiko: don and ka, with rolls")
    patterns = [
        [(0, "don"), (1, "don"), (1.5, "ka"), (2, "don"), (3, "ka"), (3.5, "ka")],
        [(0, "don"), (0.5, "ka"), (1, "don"), (2, "don"), (2.5, "don"), (3, "ka")],
        [(0, "don"), (1, "ka"), (1.5, "don"), (2, "don"), (3, "don"), (3.5, "ka")],
    ]
    for bar in range(20):
        if bar % 4 == 3:  # a roll: 8th-note triplets over beats 2-4, swelling into the next bar's don
            s.hit(bar, 0, "don", DON, 120)
            for i in range(9):
                s.hit(bar, 1 + i / 3, "don", DON, 55 + 7 * i)
            continue
        for beat, voice in patterns[bar % 4]:
            if voice == "don":
                s.hit(bar, beat, voice, DON, 127 if beat == 0 else 108)
            else:
                s.hit(bar, beat, voice, KA, 48)
    return s


def shuffle() -> Score:
    """A shuffle at 90 bpm: each beat long-short (the swung 8th on the last triplet: 0.44 s, then 0.22 s)."""
    s = Score("shuffle", 90, "shuffle")
    for bar in range(16):
        for beat in range(4):
            voice, note, velocity = ("kick", KICK, 112) if beat % 2 == 0 else ("snare", SNARE, 122)
            s.hit(bar, beat, voice, note, velocity)
            if bar % 4 == 3 and beat == 1:  # the kick pushes onto the "a" of 2
                s.hit(bar, beat + 2 / 3, "kick", KICK, 105)
            else:
                s.hit(bar, beat + 2 / 3, "skip", SNARE, 64, jitter=5)
    return s


def fills() -> Score:
    """Fills at 80 bpm: three bars of 8ths (0.375 s), then a fill of 16ths (0.19 s) or triplets (0.25 s)."""
    s = Score("fills", 80, "fills: runs of close notes")
    fill_kinds = ["16ths on 3-4", "triplets on 2-4", "16ths on 4", "16ths, the whole bar"]
    for bar in range(16):
        phrase, kind = bar % 4, fill_kinds[bar // 4]
        if phrase < 3:
            s.hit(bar, 0, "kick", KICK, 120 if bar % 4 == 0 else 110)  # the crash after a fill, loud
            for b in (0.5, 1.5, 2, 2.5, 3.5):
                s.hit(bar, b, "kick", KICK, 92)
            for b in (1, 3):
                s.hit(bar, b, "snare", SNARE, 118)
            continue
        if kind == "16ths on 3-4":
            beats = [0, 1] + [2 + i / 4 for i in range(8)]
        elif kind == "triplets on 2-4":
            beats = [0] + [1 + i / 3 for i in range(9)]
        elif kind == "16ths on 4":
            beats = [0, 0.5, 1, 2, 2.5] + [3 + i / 4 for i in range(4)]
        else:
            beats = [i / 4 for i in range(16)]
        for i, b in enumerate(beats):
            s.hit(bar, b, "fill", SNARE, 114 if i % 2 == 0 else 100)  # accents on the leading hand
    return s


def dynamics() -> Score:
    """A crescendo and decrescendo at 90 bpm on 8ths (0.33 s): velocity 12 -> 127 -> 12, twice."""
    s = Score("dynamics", 90, "crescendo and decrescendo")
    steps = 4 * 8  # 8ths in 4 bars: 4 bars up, 4 bars down
    for swell in range(2):
        for i in range(2 * steps):
            rise = i / (steps - 1) if i < steps else (2 * steps - 1 - i) / (steps - 1)
            bar, beat = divmod(i / 2, 4)
            s.hit(8 * swell + int(bar), beat, "snare", SNARE, 12 + 115 * rise, jitter=2)
    return s


SCORES = (rock, funk, wadaiko, shuffle, fills, dynamics)


def main(folder: Path = HERE) -> None:
    for make in SCORES:
        print(make().save(folder))


if __name__ == "__main__":
    main()
