"""Reading a drum score from a Standard MIDI File written with mido: tempo map, bars, tracks, velocities."""

from __future__ import annotations

from pathlib import Path

import mido
import pytest

from dtxd.clients.score import ScoreError, VolumeCurve, read_score

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

TPB = 480  # ticks per quarter note


def _file(path: Path, tracks: list[list[mido.Message | mido.MetaMessage]]) -> Path:
    mid = mido.MidiFile(ticks_per_beat=TPB)
    for i, messages in enumerate(tracks):
        track = mido.MidiTrack([mido.MetaMessage("track_name", name=f"part{i}", time=0), *messages])
        mid.tracks.append(track)
    mid.save(str(path))
    return path


def _hit(note: int, velocity: int, after: int, channel: int = 9) -> list[mido.Message]:
    """A note-on `after` ticks after the previous event, and its note-off (velocity 0) an eighth later."""
    return [
        mido.Message("note_on", note=note, velocity=velocity, time=after, channel=channel),
        mido.Message("note_on", note=note, velocity=0, time=TPB // 2, channel=channel),
    ]


def test_times_follow_the_tempo_map_and_bars_the_time_signature(tmp_path: Path) -> None:
    conductor = [
        mido.MetaMessage("set_tempo", tempo=500_000, time=0),  # 120 bpm: a quarter is 0.5 s
        mido.MetaMessage("time_signature", numerator=3, denominator=4, time=0),
        mido.MetaMessage("set_tempo", tempo=1_000_000, time=3 * TPB),  # 60 bpm from bar 2 (1.5 s)
    ]
    drums = _hit(36, 100, 0) + _hit(38, 64, TPB // 2) + _hit(36, 127, 2 * TPB + TPB // 2)
    score = read_score(_file(tmp_path / "a.mid", [conductor, drums]))
    assert [round(n.time, 6) for n in score.notes] == [0.0, 0.5, 2.5]  # 3 quarters at 0.5 s, then 1 s each
    assert [n.bar for n in score.notes] == [1, 1, 2]
    assert [n.note for n in score.notes] == [36, 38, 36] and {n.track_name for n in score.notes} == {"part1"}
    assert score.bar_starts[:2] == (0.0, 1.5) and score.seconds == pytest.approx(4.5)


def test_two_tracks_merge_in_time_order_and_the_tempo_factor_scales_time(tmp_path: Path) -> None:
    one, two = _hit(36, 90, 0) + _hit(36, 90, TPB // 2), _hit(40, 30, TPB // 2)
    score = read_score(_file(tmp_path / "b.mid", [one, two]), tempo=2.0)
    assert [(n.track, round(n.time, 6)) for n in score.notes] == [(0, 0.0), (1, 0.125), (0, 0.25)]


def test_start_bar_shifts_the_score_to_that_bar(tmp_path: Path) -> None:
    drums = _hit(36, 90, 0) + _hit(36, 90, 4 * TPB - TPB // 2) + _hit(36, 90, 4 * TPB - TPB // 2)
    score = read_score(_file(tmp_path / "c.mid", [drums])).from_bar(2)
    assert [(n.bar, round(n.time, 6)) for n in score.notes] == [(1, 0.0), (2, 2.0)]
    with pytest.raises(ScoreError, match="--start 9 is not a bar"):
        read_score(tmp_path / "c.mid").from_bar(9)


def test_velocity_maps_onto_the_volume_range_linearly_by_default() -> None:
    curve = VolumeCurve()
    assert curve(1) == pytest.approx(0.4) and curve(127) == pytest.approx(1.6) and curve(64) == pytest.approx(1.0)
    with pytest.raises(ScoreError, match="0 < low <= high <= 2"):
        VolumeCurve(0.5, 2.5)


def test_not_a_midi_file_and_a_file_without_notes_are_named(tmp_path: Path) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("not a score\n")
    with pytest.raises(ScoreError, match=r"notes\.txt is not a Standard MIDI File"):
        read_score(text)
    empty = _file(tmp_path / "empty.mid", [[mido.MetaMessage("set_tempo", tempo=500_000, time=0)]])
    with pytest.raises(ScoreError, match=r"empty\.mid has no notes"):
        read_score(empty)
    with pytest.raises(ScoreError, match="no such file"):
        read_score(tmp_path / "missing.mid")
