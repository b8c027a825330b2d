"""What the arm can play (issue 34): the stored playability table, play's velocity map and its warnings.

The table is `dtxd/models/default/playability.json`, measured by `dtxd.experiments.playability`
on lockstep runs; play reads it for the model a daemon's status names.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from dtxd import assets
from dtxd.clients.client import open_session
from dtxd.clients.play import (
    PLAYABILITY,
    VELOCITY_FLOOR,
    Arm,
    Options,
    load_playability,
    plan,
    prepare,
    reach_of,
    read_input,
    strikes,
    unlikely,
)
from dtxd.clients.score import Note, VolumeCurve
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.experiments.playability import (
    GAPS,
    LEVELS,
    QUICK_GAPS,
    QUICK_LEVELS,
    TRAIN_LEVELS,
    Probe,
    measure,
    probe_notes,
)
from tests.test_play import ZCFG, _midi, daemon  # the sim daemon of play's tests, and their MIDI files

__all__ = ["daemon"]  # a fixture: pytest finds it here


@pytest.fixture(scope="module")
def table() -> dict:
    doc = load_playability()
    assert doc is not None, f"no {PLAYABILITY}: ./dev python -m dtxd.experiments.playability writes it"
    return doc


@pytest.fixture(scope="module")
def default_entry(table: dict) -> dict:
    sha = file_hash(assets.path(assets.DEFAULT_MODEL))
    [entry] = [m for m in table["models"] if m["sha256"] == sha]
    return entry


def _default_arm() -> Arm:
    path = assets.path(assets.DEFAULT_MODEL)
    return Arm("sim", 15.0, 8, controller="dtxnet", model_type=Checkpoint(path).type, model_sha256=file_hash(path))


def _note(t: float, velocity: int, bar: int = 1) -> Note:
    return Note(t, bar, 1, "drums", 9, 38, velocity)


def test_the_stored_table_names_the_shipped_default_with_its_runs_and_the_arms_limit(table, default_entry) -> None:
    e = default_entry
    assert e["model"] == assets.DEFAULT_MODEL and e["type"] == Checkpoint(assets.path(assets.DEFAULT_MODEL)).type
    assert len(e["seeds"]) >= 3 and e["versions"]["dtxd"] and e["versions"]["torch"]
    assert e["command"].startswith("./dev python -m dtxd.experiments.playability") and e["planner"]
    assert e["probe"]["levels"] == list(LEVELS) and e["probe"]["gaps"] == list(GAPS)
    assert [g["asked"] for g in e["gaps"]] == list(TRAIN_LEVELS)
    oracle = table["oracle"]
    assert oracle["model"] == "the MuJoCo world" and len(oracle["seeds"]) >= 2
    # The loudest each strikes: the default's map tops out at it; the arm's own (the oracle's) is above 1.
    assert e["map"] == {"low": VELOCITY_FLOOR, "high": e["loudest"]}
    assert 0.5 < e["loudest"] <= 2.0 and 1.0 < oracle["loudest"] <= 2.0
    for entry in (e, oracle):  # from a level's shortest gap on, at least half the notes of every longer gap hit
        for g in entry["gaps"]:
            if g["shortest_gap_ticks"] is not None:
                longer = [c for c in g["by_gap"] if c["ticks"] >= g["shortest_gap_ticks"]]
                assert all(c["hit"] >= table["likely"] for c in longer) and g["isolated"]["hit"] >= table["likely"], g


def test_velocity_127_asks_the_loudest_strike_the_model_lands(default_entry) -> None:
    reach = reach_of(_default_arm(), load_playability())
    assert reach.curve(127) == pytest.approx(default_entry["loudest"]) and reach.curve(1) == pytest.approx(0.4)
    assert reach.loudest == pytest.approx(default_entry["loudest"])
    assert f"o 0.40..{default_entry['loudest']:.2f}" in reach.source and "dB" in reach.source
    db = 20 * math.log10(default_entry["loudest"])
    assert f"{db:+.1f} dB" in reach.source


def test_a_model_without_an_entry_keeps_the_map_before_tables_and_says_so(tmp_path: Path) -> None:
    other = dataclasses.replace(_default_arm(), model_type="3+", model_sha256="0" * 64)
    reach = reach_of(other, load_playability())
    assert reach.curve == VolumeCurve() and not reach.gaps
    assert "no playability entry for 3+ (000000000000)" in reach.source and "0.4..1.6" in reach.source
    baseline = reach_of(Arm("sim", 15.0, 8, controller="babbling"), load_playability())
    assert baseline.curve == VolumeCurve() and "controller 'babbling'" in baseline.source
    (tmp_path / "bad.json").write_text("{not json")
    assert load_playability(tmp_path / "bad.json") is None
    assert "no playability table" in reach_of(_default_arm(), None).source


def _gapped_level(entry: dict) -> tuple[float, int]:
    """A train level of the entry and its shortest gap in ticks, one of the trains' (2 < gap <= 11 ticks)."""
    found = [(g["asked"], g["shortest_gap_ticks"]) for g in entry["gaps"] if 2 < (g["shortest_gap_ticks"] or 0) <= 11]
    assert found, entry["gaps"]
    return found[0]


def test_notes_closer_than_their_volume_lands_at_are_listed_by_bar_and_time(default_entry) -> None:
    arm = _default_arm()
    level, ticks = _gapped_level(default_entry)
    reach = dataclasses.replace(reach_of(arm, load_playability()), curve=VolumeCurve(level, level))
    close, far = (ticks - 1) / 15.0, ticks / 15.0
    notes = [_note(0.0, 64), _note(close, 64), _note(2.0, 64, bar=2), _note(2.0 + far, 64, bar=2)]
    p = plan(arm, strikes(notes, arm.period, reach.curve), seconds=4.0, loop=False)
    [u] = unlikely(p, reach, 4.0, loop=False)
    assert u.strike.time == pytest.approx(close) and u.shortest == pytest.approx(far)
    line = u.line()
    assert line.startswith(f"  bar 1, {close:.3f} s, sim: o {level:.2f}, {1e3 * close:.0f} ms after") and (
        f"lands under half of those closer than {1e3 * far:.0f} ms" in line
    )
    assert u.line(bar_offset=4).startswith("  bar 5,")
    # Looped, the join counts: the first strike 2 - (2 + far) + 0 s after the last is close too.
    looped = unlikely(p, reach, 2.0 + far + close, loop=True)
    assert [x.join for x in looped] == [False, True]


def test_play_learns_the_model_from_the_daemons_status_and_warns_before_it_starts(
    daemon, default_entry, tmp_path: Path
) -> None:
    level, ticks = _gapped_level(default_entry)
    close = (ticks - 1) / 15.0  # s: a strike at `level` this soon after the previous is unlikely to land
    beats = [(0, 127), (4, 127), (4 + 2 * close, 127), (16, 1)]  # a quarter is 0.5 s, a bar 2 s
    path = _midi(tmp_path / "score.mid", {"drums": [(beat, 38, v) for beat, v in beats]})
    accepted = daemon.bridge.accepted
    lines: list[str] = []
    with open_session(ZCFG) as session:
        opts = Options(path, volume=f"{level}:{level}")
        prepare(session, opts, read_input(opts), lines.append)
        default: list[str] = []
        opts = Options(path, volume="model")
        [p] = prepare(session, opts, read_input(opts), default.append)
        plain: list[str] = []
        opts = Options(path)
        [q] = prepare(session, opts, read_input(opts), plain.append)
    # --volume: the asked o as given, the gaps the model's; the one close strike listed by bar and time.
    listed = [x for x in lines if x.startswith("  bar")]
    assert listed == [
        f"  bar 2, {2 + close:.3f} s, sim: o {level:.2f}, {1e3 * close:.0f} ms after the previous "
        f"strike; the model lands under half of those closer than {1e3 * ticks / 15:.0f} ms"
    ], lines
    assert any(x.startswith("warning: 1 of 4 strikes closer after the previous one") for x in lines), lines
    # --volume model: the map from the table of the model the status names, 127 -> its loudest.
    assert default[0].startswith(f"sim: velocities 1..127 -> o 0.40..{default_entry['loudest']:.2f}"), default
    assert [s.volume for s in p.first] == pytest.approx([default_entry["loudest"]] * 3 + [0.4])
    # No --volume: the map before tables, and a line saying that 127 asks more than the model lands.
    assert [s.volume for s in q.first] == pytest.approx([1.6] * 3 + [0.4])
    assert any("the default map 0.4:1.6: velocity 127 asks o 1.6, above the loudest" in x for x in plain), plain
    assert daemon.bridge.accepted == accepted  # nothing was sent before the start


def test_the_measurement_runs_on_the_twin_and_makes_a_table() -> None:
    probe = Probe(QUICK_LEVELS, 1, QUICK_LEVELS[:2], QUICK_GAPS)
    assert len(probe_notes(probe)) == len(QUICK_LEVELS) + 2 * len(QUICK_GAPS) * 5
    doc = measure(["default"], [0], [], probe=probe, log=lambda _: None)
    e = doc["controllers"]["default"]
    assert e["sha256"] == file_hash(assets.path(assets.DEFAULT_MODEL)) and e["seeds"] == [0]
    assert [c["level"] for c in e["isolated"]] == list(QUICK_LEVELS) and all(c["n"] >= 1 for c in e["isolated"])
    assert [g["asked"] for g in e["gaps"]] == list(QUICK_LEVELS[:2])
    assert all(c["n"] == 4 * 1 for g in e["gaps"] for c in g["by_gap"])  # a train's 4 notes after its first
    assert e["loudest"] is None or e["map"]["high"] == e["loudest"]
