"""Score targets for `dtxd eval`: `--targets score:FILE.mid[:PART]`, a MIDI score asked of the arm.

The notes become targets exactly as `dtxd play` makes them (`dtxd.clients.play`): PART is the
KEY of `dtxd play --part KEY:ROBOT` (`#N` a track index, a MIDI note number, else a track name;
without it every note); notes within half a tick are one strike, the loudest; velocity becomes o
through `--volume LOW:HIGH` (play's `VolumeCurve`, 0.4..1.6 by default); a strike less than
`TICKS_APART` ticks after the previous one is dropped, as `dtxd play --skip-unplayable` drops it,
the join of the loop included.

The run starts in silence: the score's first strike comes LEAD s into it, beyond the horizon.
A score shorter than the run loops (play's `--loop`), a longer one is cut at the run's end. The
seed picks, besides the world's noise, where in the score the run begins: a bar (the run plays
from it, and loops back to bar 1 after the last), and a phase in [0, 1) tick by which the whole
score is later, so that its notes fall differently on the control ticks (`start_of`). Seed 0
plays the score as written from bar 1; the seeds after it spread evenly over the bars and the
tick. Both are fixed per seed: a run is deterministic per seed.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtxd.clients.play import Arm, Plan, assign, parse_part, parse_volume, plan, strikes, timed
from dtxd.clients.score import ScoreError, VolumeCurve, read_score
from dtxd.control.timeline import Pattern

PREFIX = "score:"
LEAD = 1.0  # s of silence before the score's first strike: beyond T_control = 8 steps at 15 Hz
ROBOT = "eval"  # the one arm of an eval, as the robot of play's parts
GOLDEN, SILVER = (5**0.5 - 1) / 2, 2**0.5 - 1  # the seeds' steps through the bars and the tick


def is_score(targets: str) -> bool:
    """Whether a target generation names a score (`score:FILE.mid[:PART]`)."""
    return targets.startswith(PREFIX)


@dataclass(frozen=True)
class ScoreSpec:
    """`score:FILE.mid[:PART]` read apart: the file and the part (None: every note)."""

    path: Path
    part: str | None

    @property
    def label(self) -> str:
        """A name for files and tables: `score-<file stem>[-<part>]`, in characters a file name takes."""
        part = "" if self.part is None else "-" + "".join(c if c.isalnum() else "_" for c in self.part)
        return f"score-{self.path.stem}{part}"


def parse_spec(targets: str) -> ScoreSpec:
    """The file and part of `score:FILE.mid[:PART]`; ScoreError naming what is wrong.

    A file that exists takes the whole text; else the part is what follows the last colon.
    """
    if not is_score(targets):
        raise ScoreError(f"{targets!r} is not a score target: give score:FILE.mid[:PART]")
    text = targets[len(PREFIX) :]
    if not text:
        raise ScoreError("score: names no file: give score:FILE.mid[:PART]")
    if Path(text).is_file():
        return ScoreSpec(Path(text), None)
    file, sep, part = text.rpartition(":")
    if not sep or not file:
        return ScoreSpec(Path(text), None)  # read_score names the missing file
    parse_part(f"{part}:{ROBOT}")  # PART as `dtxd play --part` takes its KEY
    return ScoreSpec(Path(file), part)


@dataclass(frozen=True)
class ScoreTargets:
    """A score's strikes on one arm, and where a seed's run begins in it."""

    spec: ScoreSpec
    plan: Plan  # the strikes kept (first round and the rounds after), and those dropped
    seconds: float  # the score's length: the loop's period
    notes: int  # the notes the part takes
    offset: float  # s into the score at which the run begins: the start of the seed's bar
    phase: float  # s, in [0, 1 tick): the score is that much later on the ticks
    rate: float
    curve: VolumeCurve  # velocity to o

    def stream(self) -> Iterator[tuple[float, float]]:
        """(time from the run's start, o) of each strike asked, in time order, the score looping for ever."""
        begin = LEAD + self.phase  # the run's time of the seed's bar
        for t, s in timed(self.plan, begin - self.offset, self.seconds, loop=True):
            if t >= begin - 1e-9:  # the first round begins at the seed's bar
                yield t, s.volume

    def hits(self, seconds: float) -> list[tuple[float, float]]:
        """The strikes asked within a run of `seconds`: the score looped or cut."""
        return list(itertools.takewhile(lambda hit: hit[0] < seconds, self.stream()))

    def summary(self) -> dict:
        """What a run's record keeps of its score."""
        return {
            "file": str(self.spec.path),
            "part": self.spec.part,
            "seconds": self.seconds,
            "notes": self.notes,
            "strikes": len(self.plan.first),
            "dropped": len(self.plan.refused),  # less than TICKS_APART ticks after the previous strike
            "offset_s": self.offset,
            "phase_s": self.phase,
            "lead_s": LEAD,
            "volume": [self.curve.low, self.curve.high],  # o of velocities 1 and 127
        }


def start_of(seed: int, bars: int) -> tuple[int, float]:
    """The seed's first bar (0-based) and phase (in ticks, [0, 1)): seed 0 is the score as written.

    Weyl sequences (the golden ratio's and sqrt(2)'s fractional parts): consecutive seeds spread
    evenly over the bars and over the tick, none alike, rather than drawn (two draws can agree).
    """
    u, v = (seed * GOLDEN) % 1.0, (seed * SILVER) % 1.0
    return min(int(u * bars), bars - 1), v


def score_targets(targets: str, rate: float, T_control: int, seed: int, volume: str | None = None) -> ScoreTargets:
    """The strikes of `score:FILE.mid[:PART]` for an arm at `rate`, and the seed's start in the score."""
    spec = parse_spec(targets)
    curve = parse_volume(volume)
    score = read_score(spec.path)
    parts = [parse_part(f"{spec.part}:{ROBOT}")] if spec.part is not None else []
    (notes,) = assign(score, parts, [] if parts else [ROBOT]).values()
    arm = Arm(ROBOT, rate, T_control)
    kept = plan(arm, strikes(notes, arm.period, curve), score.seconds, loop=True)
    if not kept.first:
        raise ScoreError(f"{spec.path}: no strike to play")
    bar, phase = start_of(seed, len(score.bar_starts))
    phase *= arm.period
    return ScoreTargets(spec, kept, score.seconds, len(notes), score.bar_starts[bar], phase, rate, curve)


class ScorePattern(Pattern):
    """The eval's target generator for a score: the o of each control step from the run's start.

    A strike belongs to the step nearest to its time; steps are asked in increasing order, as the
    control task asks them (T_control ahead of each tick).
    """

    def __init__(self, targets: ScoreTargets) -> None:
        self.name = targets.spec.label
        self.targets = targets
        self._hits = targets.stream()
        self._ahead: dict[int, float] = {}
        self._until = -1  # every strike up to this step is in _ahead

    def next(self, step: int) -> float:
        while self._until < step:
            t, o = next(self._hits, (np.inf, 0.0))
            if not np.isfinite(t):  # a score whose loop keeps no strike: nothing more is asked
                self._until = step
                break
            k = round(t * self.targets.rate)
            self._ahead[k] = max(self._ahead.get(k, 0.0), o)
            self._until = k - 1  # the stream is in time order: steps before k are complete
        for old in [k for k in self._ahead if k < step]:  # asked already
            del self._ahead[old]
        return self._ahead.get(step, 0.0)
