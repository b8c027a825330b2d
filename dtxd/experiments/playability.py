"""What a model can play (issue 34): its loudest strike, and the shortest gap at which each volume lands.

    ./dev python -m dtxd.experiments.playability            # the default and the oracle -> PLAYABILITY
    ./dev python -m dtxd.experiments.playability --quick    # a smoke run, printed, nothing written
    ./dev python -m dtxd.experiments.playability --model PATH --controllers default --out FILE

A probe score, written here (`probe_score`), runs in the lockstep eval as `score:probe.mid`
(`dtxd.experiments.score_targets`, velocity to o through `--volume 0.4:2.0`, so the probe asks
exactly what it means to):

- **isolated notes**, one every ISOLATED_S = 2 s, at each asked o of LEVELS (0.4 .. 2.0), REPEATS
  times: the o each level strikes, and the loudest the model lands;
- **trains** of TRAIN notes at one volume, the notes GAPS ticks apart (2 .. 11 ticks at 15 Hz, 133
  to 733 ms), at each o of TRAIN_LEVELS, REST s of silence after each: the share of a train's
  notes after its first that land, per volume and gap. The first note of a train follows a rest
  and counts as an isolated note.

A note *hits* when a hit onset is within +-1 tick of it (matched as `dtxd eval` matches), and
*lands* when it hits with o within VOLUME_TOLERANCE = 0.3 of what the model can give,
min(asked, loudest). From those, per model (`table`): `loudest`, the highest median o struck at
a level whose isolated notes hit (LANDS = 80 % of them or more); `softest`, the lowest level
whose isolated notes land; per train level, `shortest_gap`, the smallest gap from which on
every longer gap tested at least LIKELY = half of the notes hit: a note closer than that is
unlikely to land, and `dtxd play` warns of it (its "landed" is a hit); `reliable_gap` the same
for LANDS of them, and `*_at_volume` both for notes that land; a gap where only the isolated
notes do is their shortest, ~1.5 s. And `map`, what `dtxd play` maps velocities 1 and 127 onto
by default for this model: o 0.4 (as before tables) and `loudest`.
The oracle's entry is the arm's own limit. The file keeps each model by its sha256 (what the
daemon's status names), with the seeds, the planner, the versions, the command and every note
(`--retable` computes the tables again from them). Its trains are of one volume: a soft note
right after a loud one is not measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import re
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dtxd import assets
from dtxd.clients.play import PLAYABILITY, VELOCITY_FLOOR
from dtxd.clients.score import VolumeCurve
from dtxd.config import Config
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.experiments.metrics import match
from dtxd.experiments.oracle import OracleConfig
from dtxd.perception.task import hit_volume, onsets
from dtxd.versions import versions

LEVELS = (0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0)  # asked o of the isolated notes
REPEATS = 2
ISOLATED_S = 2.0
TRAIN_LEVELS = (0.4, 0.7, 1.0, 1.3, 1.6)
GAPS = (2, 3, 4, 5, 6, 8, 11)  # ticks between a train's notes
TRAIN = 5  # notes a train
REST = 1.5  # s after a train
RATE = 15.0  # Hz, the shipped models' control rate: the gaps are whole ticks of it
VOLUME = "0.4:2.0"  # the probe's velocity map: 1 -> 0.4, 127 -> 2.0
LANDS = 0.8  # the share of notes that must land for a level to count (loudest, softest, reliable_gap)
LIKELY = 0.5  # a note closer than the gap at which this share of its volume's notes hit is unlikely to land
VOLUME_TOLERANCE = 0.3  # o: a hit lands within this of min(asked, the loudest): issue 34's volume error bar
LEVEL_TOLERANCE = 0.02  # o: a note asked this near a level is that level's
ISOLATED_TICKS = 20  # a note this many ticks or more after the previous one is isolated
FIRST = 10**6  # ticks: the gap of a run's first note (after the run's silent lead)
TPB, TEMPO = 480, 500_000  # 120 bpm: 960 MIDI ticks a second, 64 a control tick
DEFAULT_SEEDS = tuple(range(10))  # a DTXNET's run takes seconds: enough notes a cell
ORACLE_SEEDS = (0, 1)
QUICK_LEVELS, QUICK_GAPS = (0.4, 1.2, 2.0), (2, 6)


@dataclasses.dataclass(frozen=True)
class Probe:
    """The probe's design: the asked levels and gaps."""

    levels: tuple[float, ...] = LEVELS
    repeats: int = REPEATS
    train_levels: tuple[float, ...] = TRAIN_LEVELS
    gaps: tuple[int, ...] = GAPS

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {**d, "isolated_s": ISOLATED_S, "train": TRAIN, "rest_s": REST, "rate": RATE, "volume": VOLUME}


def velocity(o: float) -> int:
    """The velocity whose o under the probe's map (VOLUME) is nearest `o`."""
    curve = _curve()
    return int(min(range(1, 128), key=lambda v: abs(curve(v) - o)))


def _curve() -> VolumeCurve:
    low, high = (float(x) for x in VOLUME.split(":"))
    return VolumeCurve(low, high)


def probe_notes(probe: Probe) -> list[tuple[float, int]]:
    """(s, velocity) of every note: the isolated notes, up then down the levels, then the trains."""
    out, t = [], 0.0
    order = [*probe.levels, *reversed(probe.levels)] * math.ceil(probe.repeats / 2)
    for o in order[: probe.repeats * len(probe.levels)]:
        out.append((t, velocity(o)))
        t += ISOLATED_S
    for gap in probe.gaps:
        for o in probe.train_levels:
            for k in range(TRAIN):
                out.append((t + k * gap / RATE, velocity(o)))
            t += (TRAIN - 1) * gap / RATE + REST
    return out


def probe_score(path: Path, probe: Probe = Probe()) -> Path:
    """The probe as a one-track MIDI file at 120 bpm (its notes on whole MIDI ticks: 64 a control tick)."""
    import mido

    mid = mido.MidiFile(ticks_per_beat=TPB)
    mid.tracks.append(mido.MidiTrack([mido.MetaMessage("set_tempo", tempo=TEMPO, time=0)]))
    track, now = [mido.MetaMessage("track_name", name="probe", time=0)], 0
    for t, v in probe_notes(probe):
        at = round(t * 1e6 / TEMPO * TPB)
        track.append(mido.Message("note_on", channel=9, note=38, velocity=v, time=at - now))
        track.append(mido.Message("note_on", channel=9, note=38, velocity=0, time=0))
        now = at
    track.append(mido.MetaMessage("end_of_track", time=round(REST * 1e6 / TEMPO * TPB)))
    mid.tracks.append(mido.MidiTrack(track))
    mid.save(str(path))
    return path


# -- what a run's notes did --------------------------------------------------------------
def notes_of(series: dict) -> list[dict]:
    """Each asked note of a run: its tick, asked o, ticks after the previous one, whether it hit, o struck."""
    target, measured = np.asarray(series["target"], float), np.asarray(series["measured"], float)
    wanted = np.flatnonzero(target > 0)
    pairs = dict(match(wanted, onsets(measured)))
    out, previous = [], None
    for t in wanted:
        gap = FIRST if previous is None else int(t - previous)
        h = pairs.get(int(t))
        struck = hit_volume(measured, h) if h is not None else None
        out.append({"tick": int(t), "asked": float(target[t]), "gap": gap, "hit": h is not None, "struck": struck})
        previous = t
    return out


NOTE_KEYS = ("tick", "asked", "gap", "hit", "struck")  # a stored note's fields, in order


def _at(notes: list[dict], level: float) -> list[dict]:
    """The notes asked at `level` (the velocities' steps of o are 0.013: within LEVEL_TOLERANCE)."""
    return [n for n in notes if abs(n["asked"] - level) < LEVEL_TOLERANCE]


def _cell(notes: list[dict], key: str) -> dict:
    """n, the share that hit and the share that landed, and the o struck by the hits (median, min, max)."""
    struck = [n["struck"] for n in notes if n["hit"]]
    share = {k: sum(n[k] for n in notes) / len(notes) if notes else math.nan for k in ("hit", key)}
    cell = {
        "n": len(notes),
        "hit": share["hit"],
        "landed": share[key],
        "gap_min": min((n["gap"] for n in notes), default=None),
    }
    if struck:
        cell |= {"struck_median": float(np.median(struck)), "struck_min": min(struck), "struck_max": max(struck)}
    return cell


def _shortest(alone: dict, cells: dict[int, dict], key: str, share: float) -> float | None:
    """The smallest gap (ticks) from which on every longer gap tested has `share` of its notes `key`; the
    shortest gap of the isolated notes where only they do; None where not even they do."""
    if not (alone["n"] and alone[key] >= share):
        return None
    shortest = alone["gap_min"]
    for g in sorted(cells, reverse=True):  # down from the longest, while every gap does
        if not (cells[g]["n"] and cells[g][key] >= share):
            break
        shortest = g
    return shortest


def _gap_entry(o: float, alone: dict, cells: dict[int, dict]) -> dict:
    """A train level's row: the shortest gaps by each rule, and the shares per gap."""
    row: dict = {"asked": o}
    for name, key, share in (
        ("shortest_gap", "hit", LIKELY),  # closer than this, under half of them hit: play warns
        ("reliable_gap", "hit", LANDS),
        ("shortest_gap_at_volume", "landed", LIKELY),
        ("reliable_gap_at_volume", "landed", LANDS),
    ):
        ticks = _shortest(alone, cells, key, share)
        row[f"{name}_ticks"], row[f"{name}_s"] = ticks, ticks / RATE if ticks is not None else None
    return {**row, "isolated": alone, "by_gap": [{"ticks": g, "s": g / RATE, **c} for g, c in cells.items()]}


def table(notes: list[dict], probe: Probe) -> dict:
    """A model's playability from the notes of its probe runs (`notes_of`, every seed's together).

    `loudest`: the highest median o struck among the levels whose isolated notes hit (LANDS of
    them); a note *lands* when it hits with o within VOLUME_TOLERANCE of what the model can give,
    min(asked, loudest); `softest`: the lowest level whose isolated notes land; per train level,
    the shortest gap from which on every longer gap's notes land.
    """
    isolated = [n for n in notes if n["gap"] >= ISOLATED_TICKS]
    hits = {o: _cell(_at(isolated, o), "hit") for o in probe.levels}
    hitting = [o for o, c in hits.items() if c["n"] and c["hit"] >= LANDS and "struck_median" in c]
    loudest = max((hits[o]["struck_median"] for o in hitting), default=None)
    loudest_asked = next((o for o in hitting if hits[o]["struck_median"] >= loudest - 0.05), None)
    reach = loudest if loudest is not None else 0.0
    notes = [{**n, "landed": n["hit"] and abs(n["struck"] - min(n["asked"], reach)) <= VOLUME_TOLERANCE} for n in notes]
    isolated = [n for n in notes if n["gap"] >= ISOLATED_TICKS]
    by_level = {o: _cell(_at(isolated, o), "landed") for o in probe.levels}
    softest = min((o for o, c in by_level.items() if c["n"] and c["landed"] >= LANDS), default=None)
    gaps = []
    for o in probe.train_levels:
        mine = _at(notes, o)
        cells = {g: _cell([n for n in mine if n["gap"] == g], "landed") for g in probe.gaps}
        alone = _cell([n for n in mine if n["gap"] >= ISOLATED_TICKS], "landed")
        gaps.append(_gap_entry(o, alone, cells))
    low = VELOCITY_FLOOR  # velocity 1 asks what it asked before tables; `softest` says whether it lands
    high = max(low, loudest) if loudest is not None else None
    return {
        "loudest": loudest,  # o: the loudest median strike of isolated notes that hit
        "loudest_asked": loudest_asked,  # the lowest asked o that strikes within 0.05 of it
        "softest": softest,  # the lowest asked o whose isolated notes land
        "map": {"low": low, "high": high} if high is not None else None,  # o of velocities 1 and 127
        "isolated": [
            {"level": o, "asked": float(np.mean([n["asked"] for n in _at(isolated, o)] or [o])), **c}
            for o, c in by_level.items()
        ],
        "gaps": gaps,
    }


# -- the runs ----------------------------------------------------------------------------
def measure(
    controllers: Sequence[str] = ("default", "oracle"),
    seeds: Sequence[int] = DEFAULT_SEEDS,
    oracle_seeds: Sequence[int] = ORACLE_SEEDS,
    model: Path | None = None,
    probe: Probe = Probe(),
    oracle_samples: int | None = None,
    log=print,
) -> dict:
    """Every controller's playability, from the probe run in lockstep on each of its seeds."""
    import torch

    from dtxd.experiments.evaluate import run_one

    torch.set_num_threads(1)  # as the eval's runs (one thread: more only spin on a small machine)
    cfg = Config()
    if model is not None:
        cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, model=str(model)))
    samples = oracle_samples or OracleConfig().samples
    out = {}
    with tempfile.TemporaryDirectory() as scratch:
        path = probe_score(Path(scratch) / "probe.mid", probe)
        digest = file_hash(path)
        from dtxd.clients.score import read_score
        from dtxd.experiments.score_targets import LEAD

        seconds = LEAD + read_score(path).seconds
        for name in controllers:
            mine = oracle_seeds if name == "oracle" else seeds
            notes, walls = [], []
            for seed in mine:
                t0 = time.monotonic()
                oracle = OracleConfig(samples=samples, seed=seed)
                r = run_one(cfg, name, f"score:{path}", seconds, seed, assets.models(), oracle, True, volume=VOLUME)
                walls.append(time.monotonic() - t0)
                notes += notes_of(r["series"])
                log(
                    f"playability: {name} seed {seed}: F1 {r['f1']:.2f}, volume error {r['volume_error']:.2f}, "
                    f"{r['n_targets']} notes ({walls[-1]:.0f} s)"
                )
            entry = {
                "controller": name,
                "seeds": list(mine),
                "wall_s": sum(walls),
                **_identity(cfg, name, samples),
                **table(notes, probe),
                "notes": [_stored([n[k] for k in NOTE_KEYS]) for n in notes],  # every seed's, for `--retable`
            }
            log(f"playability: {name}: {summary(entry)}")
            out[name] = entry
    return {"probe": {**probe.as_dict(), "sha256": digest, "seconds": seconds}, "controllers": out}


def _identity(cfg: Config, name: str, samples: int) -> dict:
    """What ran: the checkpoint (path, type, sha256) and planner of a DTXNET; the oracle's search."""
    if name == "oracle":
        return {"model": "the MuJoCo world", "oracle_samples": samples}
    from dtxd.experiments.evaluate import _model, _setup

    models = assets.models()
    path, run_cfg = _model(models, name, cfg), _setup(cfg, name)
    try:
        shown = str(path.resolve().relative_to(models.resolve().parent))
    except ValueError:
        shown = str(path)
    return {
        "model": shown,
        "type": Checkpoint(path).type,
        "sha256": file_hash(path),
        "planner": dataclasses.asdict(run_cfg.planner),
    }


def summary(entry: dict) -> str:
    """One line: the loudest o, the map and the shortest gaps."""

    def f(x):
        return "-" if x is None else f"{x:.2f}"

    def ms(x):
        return f"{1e3 * x:.0f} ms" if x is not None else "never"

    gaps = ", ".join(
        f"o {g['asked']:g}: {ms(g['shortest_gap_s'])} (80 %: {ms(g['reliable_gap_s'])}; "
        f"at its volume {ms(g['shortest_gap_at_volume_s'])})"
        for g in entry["gaps"]
    )
    m = entry["map"] or {}
    return (
        f"loudest o {f(entry['loudest'])} (asked {f(entry['loudest_asked'])}), softest asked {f(entry['softest'])}, "
        f"map {f(m.get('low'))}:{f(m.get('high'))}; shortest gaps {gaps}"
    )


def write(doc: dict, out: Path, command: str) -> dict:
    """Merge into the file at `out`: each model by its sha256 (others kept), the oracle as the arm's limit."""
    old = json.loads(out.read_text()) if out.exists() else {}
    models = {m["sha256"]: m for m in old.get("models", [])}
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    stamp = {"date": now, "command": command, "versions": versions(), "probe": doc["probe"]}
    for name, entry in doc["controllers"].items():
        if name == "oracle":
            old["oracle"] = {**entry, **stamp}
        else:
            models[entry["sha256"]] = {**entry, **stamp}
    new = {
        "what": (
            "dtxd play's map of velocity onto o and its gap warnings, per model (by sha256): "
            "dtxd/experiments/playability.py measures them (issue 34); the oracle is the arm's own limit"
        ),
        "lands": LANDS,
        "likely": LIKELY,
        "models": sorted(models.values(), key=lambda m: m["model"]),
        "oracle": old.get("oracle"),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(_dumps(new))
    return new


def _stored(row: list) -> list:
    """A note's row as stored: o to 4 decimals (it is good to about 1e-3)."""
    return [round(x, 4) if isinstance(x, float) else x for x in row]


def _dumps(doc: dict) -> str:
    """Indented JSON with each list of plain values on one line (the notes: a row each)."""
    text = json.dumps(doc, indent=2, default=_json)
    return re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m[1].split()) + "]", text) + "\n"


def _json(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return float(x)


def _ints(text: str) -> list[int]:
    return [int(s) for s in text.split(",") if s]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dtxd.experiments.playability", description=__doc__.split("\n")[0])
    p.add_argument("--controllers", default="default,oracle", help="comma list (default default,oracle)")
    p.add_argument("--seeds", type=_ints, default=list(DEFAULT_SEEDS), help="a DTXNET's seeds (default 0,1,2)")
    p.add_argument("--oracle-seeds", type=_ints, default=list(ORACLE_SEEDS), help="the oracle's (default 0,1)")
    p.add_argument("--model", type=Path, help="the checkpoint `default` runs (default: the shipped default)")
    p.add_argument("--oracle-samples", type=int, help="the oracle's rollouts a tick")
    p.add_argument("--out", type=Path, default=assets.path(PLAYABILITY), help="the table (default: beside the model)")
    p.add_argument("--quick", action="store_true", help="3 levels, 2 gaps, seed 0: printed, nothing written")
    p.add_argument("--retable", action="store_true", help="no runs: the tables of --out again from its stored notes")
    args = p.parse_args(argv)
    log = lambda text: print(text, file=sys.stderr, flush=True)  # noqa: E731
    if args.retable:
        retable(args.out)
        log(f"wrote {args.out}")
        return 0
    probe = Probe(QUICK_LEVELS, 1, QUICK_LEVELS[:2], QUICK_GAPS) if args.quick else Probe()
    seeds, oracle_seeds = ([0], [0]) if args.quick else (args.seeds, args.oracle_seeds)
    command = " ".join(["./dev python -m dtxd.experiments.playability", *(sys.argv[1:] if argv is None else argv)])
    for name in args.controllers.split(","):  # each written as it is done: the oracle takes long
        doc = measure([name], seeds, oracle_seeds, args.model, probe, args.oracle_samples, log=log)
        if args.quick:
            print(json.dumps(doc, indent=2, default=_json))
            continue
        write(doc, args.out, command)
        log(f"wrote {name} into {args.out}")
    return 0


def retable(path: Path) -> dict:
    """The tables of the file at `path` computed again from the notes each entry keeps (after a change of `table`)."""
    doc = json.loads(path.read_text())
    doc["lands"], doc["likely"] = LANDS, LIKELY
    for entry in [*doc["models"], doc["oracle"]]:
        if entry is None:
            continue
        d = entry["probe"]
        probe = Probe(tuple(d["levels"]), d["repeats"], tuple(d["train_levels"]), tuple(d["gaps"]))
        entry["notes"] = [_stored(n) for n in entry["notes"]]
        entry.update(table([dict(zip(NOTE_KEYS, n, strict=True)) for n in entry["notes"]], probe))
    doc["retabled"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    path.write_text(_dumps(doc))
    return doc


if __name__ == "__main__":
    sys.exit(main())
