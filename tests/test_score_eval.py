"""Score targets for `dtxd eval` (`score:FILE.mid[:PART]`), the score suite and its benchmark (issue 34)."""

from __future__ import annotations

import json
from pathlib import Path

import mido
import numpy as np
import pytest

from dtxd.clients.play import Arm, parse_volume, plan, strikes
from dtxd.clients.score import ScoreError, read_score
from dtxd.experiments.score_targets import LEAD, ScorePattern, parse_spec, score_targets, start_of

RATE = 15.0
SUITE = Path(__file__).resolve().parent.parent / "docs" / "scores"


def _write(path: Path, tracks: dict[str, list[tuple[float, int, int]]], bpm: float = 120.0) -> Path:
    """A type-1 file: a tempo track, then a track per name of (beat, note, velocity), 4/4."""
    mid = mido.MidiFile(type=1, ticks_per_beat=480)
    meta = mido.MidiTrack([mido.MetaMessage("set_tempo", tempo=mido.bpm2tempo(bpm), time=0)])
    mid.tracks.append(meta)
    for name, notes in tracks.items():
        track, now = mido.MidiTrack([mido.MetaMessage("track_name", name=name, time=0)]), 0
        for beat, note, velocity in notes:
            tick = round(beat * 480)
            track.append(mido.Message("note_on", channel=9, note=note, velocity=velocity, time=tick - now))
            track.append(mido.Message("note_off", channel=9, note=note, velocity=0, time=10))
            now = tick + 10
        mid.tracks.append(track)
    mid.save(str(path))
    return path


@pytest.fixture
def two_bars(tmp_path: Path) -> Path:
    """Two bars at 120 bpm (4 s): kick on the beats 0, 2, 4, 6 (v 100), snare on 1, 3, 5, 7 at v 20..80."""
    kick = [(b, 36, 100) for b in (0, 2, 4, 6)]
    snare = [(b, 38, 20 * (k + 1)) for k, b in enumerate((1, 3, 5, 7))]
    return _write(tmp_path / "two-bars.mid", {"kick": kick, "snare": snare})


def test_a_score_shorter_than_the_run_loops_and_a_longer_one_is_cut(two_bars: Path) -> None:
    st = score_targets(f"score:{two_bars}", RATE, 8, 0)
    assert st.seconds == pytest.approx(4.0) and st.offset == 0 and st.phase == 0  # seed 0: as written
    looped = st.hits(LEAD + 10.0)  # 10 s of score: 2.5 rounds, 8 strikes a round
    assert len(looped) == 20
    times = np.array([t for t, _ in looped]) - LEAD
    np.testing.assert_allclose(times, 0.5 * np.arange(20), atol=1e-6)
    assert [o for _, o in looped[8:16]] == [o for _, o in looped[:8]]  # each round the same volumes
    cut = st.hits(LEAD + 1.6)
    assert len(cut) == 4 and cut[-1][0] < LEAD + 1.6


def test_velocity_maps_to_o_as_play_maps_it_with_the_volume_range(two_bars: Path) -> None:
    for volume in (None, "0.5:1.3"):
        st = score_targets(f"score:{two_bars}", RATE, 8, 0, volume)
        score = read_score(two_bars)
        arm = Arm("x", RATE, 8)
        played = plan(arm, strikes(score.notes, arm.period, parse_volume(volume)), score.seconds, loop=True).first
        assert [(round(t - LEAD, 6), o) for t, o in st.hits(LEAD + 4.0)] == [
            (round(s.time, 6), s.volume) for s in played
        ]
    st = score_targets(f"score:{two_bars}", RATE, 8, 0, "0.5:1.3")
    o = dict((round(t - LEAD, 3), o) for t, o in st.hits(LEAD + 4.0))
    assert o[0.0] == pytest.approx(0.5 + 0.8 * 99 / 126) and o[0.5] == pytest.approx(0.5 + 0.8 * 19 / 126)
    assert st.summary()["volume"] == [0.5, 1.3]


def test_a_part_picks_notes_as_plays_part_key(two_bars: Path) -> None:
    def volumes(spec: str) -> list[float]:
        return [round(o, 4) for _, o in score_targets(spec, RATE, 8, 0).hits(LEAD + 4.0)]

    kick = volumes(f"score:{two_bars}:kick")
    assert len(kick) == 4 and set(kick) == {round(0.4 + 1.2 * 99 / 126, 4)}
    assert volumes(f"score:{two_bars}:#1") == kick  # track index
    assert volumes(f"score:{two_bars}:36") == kick  # MIDI note number
    assert len(volumes(f"score:{two_bars}:snare")) == 4
    assert parse_spec(f"score:{two_bars}:snare").label == "score-two-bars-snare"
    with pytest.raises(ScoreError, match="takes no note"):
        score_targets(f"score:{two_bars}:hihat", RATE, 8, 0)
    with pytest.raises(ScoreError, match="no such file"):
        score_targets("score:nowhere.mid", RATE, 8, 0)


def test_strikes_too_close_are_dropped_as_play_drops_them(tmp_path: Path) -> None:
    # 16ths at 240 bpm: 62.5 ms apart, under 2 ticks of 15 Hz: every second one goes
    path = _write(tmp_path / "fast.mid", {"fast": [(i / 4, 38, 100) for i in range(16)]}, bpm=240)
    st = score_targets(f"score:{path}", RATE, 8, 0)
    assert st.summary()["dropped"] > 0
    times = [t for t, _ in st.hits(LEAD + st.seconds)]
    assert min(np.diff(times)) >= 2 / RATE - 1e-9
    assert len(times) == st.summary()["strikes"]


def test_each_seed_has_its_own_start_and_the_same_seed_the_same_targets(two_bars: Path) -> None:
    assert start_of(0, 16) == (0, 0.0)
    starts = [start_of(seed, 16) for seed in range(6)]
    assert len({b for b, _ in starts}) == 6 and all(0 <= p < 1 for _, p in starts)  # no two seeds alike
    again = [start_of(seed, 16) for seed in range(6)]
    assert starts == again
    a, b = (score_targets(f"score:{two_bars}", RATE, 8, 3).hits(20.0) for _ in range(2))
    assert a == b
    other = score_targets(f"score:{two_bars}", RATE, 8, 4).hits(20.0)
    assert other != a and len(other) == pytest.approx(len(a), abs=1)


def test_the_pattern_asks_each_strike_on_its_nearest_step(two_bars: Path) -> None:
    st = score_targets(f"score:{two_bars}", RATE, 8, 1)
    pattern = ScorePattern(st)
    asked = {k: o for k in range(300) if (o := pattern.next(k)) > 0}
    want = {round(t * RATE): o for t, o in st.hits(20.0)}
    assert asked == {k: o for k, o in want.items() if k < 300} and len(asked) == 38  # 19 s, 2 strikes a second
    assert min(asked) >= LEAD * RATE and pattern.name == "score-two-bars"


@pytest.mark.batch
def test_a_lockstep_run_on_a_score_is_deterministic_per_seed_and_asks_the_score(two_bars: Path) -> None:
    from dtxd.config import Config
    from dtxd.experiments.evaluate import run_lockstep, tick_series
    from dtxd.perception.task import SoundCalibration

    cal, spec = SoundCalibration(0.05, 0.2), f"score:{two_bars}"
    runs = [run_lockstep(Config(), "type0", spec, 4.0, 2, None, cal, None, None, volume="0.5:1.5") for _ in range(2)]
    a, b = (tick_series(r) for r in runs)
    for key in ("target", "measured"):
        np.testing.assert_array_equal(a[key], b[key])
    st = score_targets(spec, RATE, Config().control.T_control, 2, "0.5:1.5")
    want = np.zeros(len(a["target"]))
    for t, o in st.hits(len(want) / RATE):
        if round(t * RATE) < len(want):
            want[round(t * RATE)] = o
    np.testing.assert_allclose(a["target"], want)
    other = tick_series(run_lockstep(Config(), "type0", spec, 4.0, 3, None, cal, None, None, volume="0.5:1.5"))
    assert not np.array_equal(a["target"], other["target"])  # another start in the score


@pytest.mark.batch
def test_dtxd_eval_takes_score_targets_and_keeps_the_start_in_each_record(two_bars: Path, tmp_path: Path) -> None:
    from dtxd.cli import main

    out = tmp_path / "eval"
    args = ["eval", "--lockstep", "--jobs", "1", "--controllers", "silent,type0", "--seeds", "2"]
    args += ["--targets", f"score:{two_bars}:kick", "--minutes", "0.1", "--volume", "0.5:1.5", "--out", str(out)]
    assert main(args) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["volume"] == "0.5:1.5" and len(doc["results"]) == 4
    for r in doc["results"]:
        assert r["targets"] == f"score:{two_bars}:kick" and r["score_targets"]["part"] == "kick"
        assert r["score_targets"]["strikes"] == 4 and r["n_targets"] == 5  # 6 s: a kick a second after the lead
    assert {r["score_targets"]["offset_s"] for r in doc["results"]} == {0.0, 2.0}  # seed 1 begins at bar 2


def test_score_targets_are_refused_in_real_time_and_a_bad_part_before_any_run(two_bars: Path, tmp_path: Path, capsys):
    from dtxd.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--controllers", "type0", "--targets", f"score:{two_bars}", "--out", str(out)]) == 78
    assert "--lockstep" in capsys.readouterr().err
    bad = ["eval", "--lockstep", "--controllers", "type0", "--targets", f"score:{two_bars}:ride", "--out", str(out)]
    assert main(bad) == 65
    assert "takes no note" in capsys.readouterr().err and not (out / "results.json").exists()


def test_the_suite_holds_six_scores_of_30_to_60_s_that_its_script_writes_again(tmp_path: Path, monkeypatch) -> None:
    import importlib.util
    import sys

    names = sorted(p.stem for p in SUITE.glob("*.mid"))
    assert names == ["dynamics", "fills", "funk", "rock", "shuffle", "wadaiko"]
    for name in names:
        st = score_targets(f"score:{SUITE / name}.mid", RATE, 8, 0)
        assert 30 <= st.seconds <= 60, name
        assert st.summary()["dropped"] == 0, name  # every note playable by play's rule, the loop's join too
        gaps = np.diff([t for t, _ in st.hits(LEAD + st.seconds)])
        assert gaps.min() >= 0.16, name
    spec = importlib.util.spec_from_file_location("make_scores", SUITE / "make_scores.py")
    make = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "make_scores", make)  # its dataclasses look their module up
    spec.loader.exec_module(make)
    make.main(tmp_path)
    for name in names:
        assert (tmp_path / f"{name}.mid").read_bytes() == (SUITE / f"{name}.mid").read_bytes(), name
    funk = read_score(SUITE / "funk.mid")
    ghosts, backbeat = ([n.velocity for n in funk.notes if n.track_name == t] for t in ("ghost", "snare"))
    assert max(ghosts) < 40 and min(backbeat) > 100  # soft between loud
    assert {n.track_name for n in read_score(SUITE / "wadaiko.mid").notes} == {"don", "ka"}


def test_the_bench_asks_each_strike_of_a_score_once_by_default() -> None:
    from benchmarks.scores import _minutes

    for name in ("rock", "wadaiko"):
        path = SUITE / f"{name}.mid"
        ticks = round(60 * _minutes(path, None) * RATE)  # as the eval counts its ticks
        for seed in range(4):
            st = score_targets(f"score:{path}", RATE, 8, seed)
            steps = [round(t * RATE) for t, _ in st.hits(ticks / RATE + 1.0)]
            assert sum(k < ticks for k in steps) == st.summary()["strikes"], (name, seed)


@pytest.mark.slow
@pytest.mark.batch
def test_the_score_bench_runs_every_controller_on_a_tiny_setting(tmp_path: Path) -> None:
    from benchmarks.__main__ import main

    out, report = tmp_path / "results.json", tmp_path / "report"
    args = ["scores", "--quick", "--scores", "rock", "--seeds", "2", "--oracle-samples", "12"]
    assert main([*args, "--report", str(report), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())["scores"]
    (row,) = doc["scores"]
    assert row["score"] == "rock" and set(row["controllers"]) == {"default", "3+", "type0", "oracle"}
    assert doc["seeds"] == [0, 1] and doc["minutes"] == 0.05 and row["default_over_oracle"] > 0
    for figures in row["controllers"].values():
        assert 0 <= figures["f1"] <= 1 and figures["score"] >= 0
    table = (report / "scores.md").read_text()
    assert "| rock | default |" in table and "| oracle |" in table
    assert (report / "rock.png").stat().st_size > 10_000
    runs = json.loads((report / "scores.json").read_text())["runs"]
    assert len(runs) == 8 and {r["start"]["offset_s"] for r in runs} == {0.0, 21.6}  # seed 1: bar 10 of 16


def test_the_score_bench_runs_the_default_under_a_config_file_and_keeps_its_planner(tmp_path: Path) -> None:
    from benchmarks.__main__ import main

    config = tmp_path / "quiet.toml"
    config.write_text("[planner]\nquiet = 1.0\n\n[control]\nT_control = 10\n")
    out, report = tmp_path / "results.json", tmp_path / "report"
    args = ["scores", "--quick", "--scores", "rock", "--controllers", "default", "--config", str(config)]
    assert main([*args, "--report", str(report), "--out", str(out)]) == 0
    doc = json.loads((report / "scores.json").read_text())
    assert doc["planner"]["quiet"] == 1.0 and doc["control"]["T_control"] == 10 and doc["config"] == str(config)
    assert f"--config {config}" in doc["command"] and [r["controller"] for r in doc["runs"]] == ["default"]
    [run] = doc["runs"]  # the score's name, and the score (the metric) a number
    assert run["name"] == "rock" and isinstance(run["score"], float)
