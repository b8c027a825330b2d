"""The score suite (issue 34): the default, the paper's 3+, Type 0 and the oracle on every score, lockstep.

    ./dev bench scores                               # every score of docs/scores/, seed 0, each its length
    ./dev bench scores --seeds 3 --minutes 1         # seeds 0-2, a minute a score (looped)
    ./dev bench scores --scores rock,funk --controllers default,oracle --seeds 1 --minutes 0.1

Each score runs as `dtxd eval --lockstep --targets score:FILE.mid` (`dtxd.experiments.score_targets`):
velocity to o as `dtxd play` maps it (`--volume`), the seed choosing the world's noise and where
in the score the run begins. Without `--minutes` a run lasts the score's length (and the lead
of silence before it), so that each strike is asked once. Per score and controller it reports
F1, the score (the mean L_o), the volume error and the unrequested hits a minute, mean and
spread over the seeds, and the default's score over the oracle's; it draws the target, the
default's and the oracle's o over time (the first seed) into REPORT/<score>.png and writes the
table, REPORT/scores.md, and every run's figures, REPORT/scores.json. The runner keeps the
summary in benchmarks/results.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dtxd import assets
from dtxd.clients.score import read_score
from dtxd.config import Config, load
from dtxd.experiments.evaluate import evaluate, summarise
from dtxd.experiments.oracle import OracleConfig
from dtxd.experiments.score_targets import LEAD

ROOT = Path(__file__).resolve().parent.parent
SUITE = ROOT / "docs" / "scores"
REPORT = ROOT / "docs" / "results" / "scores"
CONTROLLERS = ("default", "3+", "type0", "oracle")
FIGURES = ("f1", "score", "volume_error", "unrequested_per_min", "precision", "recall")
QUICK_MINUTES = 0.05  # 3 s a run
RATE = 15.0  # Hz: the shipped models' control rate, for a score's length in ticks


def add_arguments(p: argparse._ActionsContainer) -> None:
    """The benchmark's own options on the runner's command line (`./dev bench scores ...`)."""
    p.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per score, seed, seed + 1, ... (default 1)")
    p.add_argument("--minutes", type=float, help="control time per run (default: each score's length)")
    p.add_argument("--scores", help="comma list of score names of docs/scores/ (default: all)")
    p.add_argument("--controllers", help=f"comma list (default {','.join(CONTROLLERS)})")
    p.add_argument("--jobs", type=int, default=1, help="lockstep runs side by side (default 1)")
    p.add_argument("--volume", metavar="LOW:HIGH", help="o of velocities 1 and 127 (play's 0.4:1.6)")
    p.add_argument("--oracle-samples", type=int, default=OracleConfig().samples, help="rollouts a tick")
    p.add_argument("--report", type=Path, help=f"folder of the table and plots (default {REPORT})")
    p.add_argument("--config", type=Path, help="a dtxd config file (TOML) for the runs, e.g. [planner] (default none)")


def options(args: argparse.Namespace) -> dict:
    """run()'s keywords from the parsed command line."""
    names = (
        "seed",
        "seeds",
        "minutes",
        "scores",
        "controllers",
        "jobs",
        "volume",
        "oracle_samples",
        "report",
        "config",
    )
    return {k: getattr(args, k) for k in names}


def suite(names: str | None = None) -> list[Path]:
    """The suite's scores in docs/scores/, all or those named (a comma list of file stems)."""
    found = sorted(SUITE.glob("*.mid"))
    if names is None:
        return found
    by = {p.stem: p for p in found}
    wanted = names.split(",")
    unknown = [n for n in wanted if n not in by]
    if unknown:
        raise ValueError(f"--scores: no {', '.join(unknown)} in {SUITE} (there: {', '.join(by)})")
    return [by[n] for n in wanted]


def run(
    quick: bool = False,
    seed: int = 0,
    seeds: int = 1,
    minutes: float | None = None,
    scores: str | None = None,
    controllers: str | None = None,
    jobs: int = 1,
    volume: str | None = None,
    oracle_samples: int | None = None,
    report: Path | None = None,
    config: Path | None = None,
) -> dict:
    """Every controller on every score; `--quick`: 3 s a run, the report in a temporary folder unless given."""
    names = controllers.split(",") if controllers else list(CONTROLLERS)
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    if quick and minutes is None:
        minutes = QUICK_MINUTES
    paths = suite(scores)
    seed_list = list(range(seed, seed + seeds))
    oracle = OracleConfig(samples=oracle_samples or OracleConfig().samples, seed=seed)
    # the shipped default under the default planner, as `dtxd run` runs it; or as a config file sets it
    cfg = load(config) if config is not None else Config()
    with tempfile.TemporaryDirectory() as scratch:
        folder = report or (Path(scratch) / "report" if quick else REPORT)
        folder.mkdir(parents=True, exist_ok=True)
        started = time.monotonic()
        per_score, runs = [], []
        for i, path in enumerate(paths, 1):
            length = _minutes(path, minutes)
            print(
                f"scores [{i}/{len(paths)}] {path.stem}: {', '.join(names)} x {len(seed_list)} seeds, "
                f"{60 * length:.1f} s a run ({time.monotonic() - started:.0f} s so far)",
                file=sys.stderr,
                flush=True,
            )
            t0 = time.monotonic()
            results = evaluate(
                cfg,
                names,
                [f"score:{path}"],
                length,
                seed_list,
                Path(scratch) / path.stem,
                assets.models(),
                oracle,
                lockstep=True,
                jobs=jobs,
                volume=volume,
            )
            rows = summarise(results)
            per_score.append(_row(path, rows, results, time.monotonic() - t0))
            runs += [_run(path, r) for r in results]
            _plot(path, results, folder / f"{path.stem}.png")
            print(f"scores [{i}/{len(paths)}] {path.stem}: {_line(per_score[-1])}", file=sys.stderr, flush=True)
        wall = time.monotonic() - started
        doc = {
            "command": _command(seed, seeds, minutes, scores, controllers, jobs, volume, oracle.samples, config),
            "config": str(config) if config is not None else None,
            "planner": dataclasses.asdict(cfg.planner),  # the default's ([planner]; the paper's types run theirs)
            "control": dataclasses.asdict(cfg.control),
            "controllers": names,
            "seeds": seed_list,
            "minutes": minutes,  # None: each score's length
            "volume": volume,
            "oracle_samples": oracle.samples,
            "jobs": jobs,
            "wall_s": wall,
            "wall_s_by_controller": {c: sum(r["wall_s"] for r in runs if r["controller"] == c) for c in names},
            "scores": per_score,
            "targets": {  # issue 34's lines for the default, on every score
                "default_f1_min": 0.9,
                "default_volume_error_max": 0.3,
                "default_over_oracle_max": 2.0,
                "default_and_oracle_wall_s_max": 900,
            },
        }
        (folder / "scores.md").write_text(table(doc))
        (folder / "scores.json").write_text(json.dumps({**doc, "runs": runs}, indent=2, default=float) + "\n")
        doc["report"] = str(folder) if report or not quick else None
    return doc


def _minutes(path: Path, minutes: float | None) -> float:
    """A run's minutes: as asked, else the score's lead and length (each strike once, wherever the seed begins)."""
    if minutes is not None:
        return minutes
    return (LEAD + read_score(path).seconds) / 60.0


def _row(path: Path, rows: list[dict], results: list[dict], wall: float) -> dict:
    """A score's figures per controller (mean and std over the seeds), and the default's score over the oracle's."""
    info = results[0]["score_targets"]
    by = {r["controller"]: r for r in rows}
    row = {
        "score": path.stem,
        "file": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path),
        "seconds": info["seconds"],
        "strikes": info["strikes"],
        "dropped": info["dropped"],
        "targets_per_run": float(np.mean([r["n_targets"] for r in results])),
        "wall_s": wall,
        "controllers": {c: {k: r[k] for m in FIGURES for k in (m, f"{m}_std")} for c, r in by.items()},
    }
    if "default" in by and "oracle" in by:
        default, oracle = by["default"]["score"], by["oracle"]["score"]
        row["default_over_oracle"] = default / oracle if oracle else math.inf
    return row


def _run(path: Path, r: dict) -> dict:
    """One run's figures for the JSON."""
    keep = ("controller", "seed", "ticks", "n_hits", "n_targets", "wall_s", *FIGURES)
    return {"name": path.stem, **{k: r[k] for k in keep}, "start": r["score_targets"]}  # "score": the metric


def _line(row: dict) -> str:
    cells = [
        f"{c} F1 {f['f1']:.2f} score {f['score']:.3f} vol.err {f['volume_error']:.2f}"
        for c, f in row["controllers"].items()
    ]
    ratio = f"; default/oracle {row['default_over_oracle']:.1f}" if "default_over_oracle" in row else ""
    return "; ".join(cells) + ratio + f" ({row['wall_s']:.0f} s)"


def _cell(f: dict, key: str, digits: int, spread: bool) -> str:
    mean, std = f[key], f[f"{key}_std"]
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if spread else f"{mean:.{digits}f}"


def table(doc: dict) -> str:
    """The markdown table: a row per score and controller, and the default's score over the oracle's."""
    spread = len(doc["seeds"]) > 1
    first, last = doc["seeds"][0], doc["seeds"][-1]
    seeds = f"seeds {first}-{last} (mean ± std over them)" if spread else f"seed {first}"
    length = "each run the score's length" if doc["minutes"] is None else f"{doc['minutes']:g} min a run"
    lines = [
        f"Score suite, lockstep, {seeds}, {length}; `{doc['command']}`; {doc['wall_s']:.0f} s in all.",
        "",
        "| score | controller | F1 | score (L_o) | volume error | unrequested/min | precision | recall | "
        "default / oracle |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in doc["scores"]:
        ratio = row.get("default_over_oracle")
        for c, f in row["controllers"].items():
            cells = [row["score"] if c == next(iter(row["controllers"])) else "", c]
            cells += [_cell(f, "f1", 2, spread), _cell(f, "score", 3, spread), _cell(f, "volume_error", 2, spread)]
            cells += [_cell(f, "unrequested_per_min", 1, spread), _cell(f, "precision", 2, spread)]
            cells += [_cell(f, "recall", 2, spread), f"{ratio:.2f}" if c == "default" and ratio is not None else ""]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _command(seed, seeds, minutes, scores, controllers, jobs, volume, samples, config=None) -> str:
    parts = ["./dev bench scores", f"--seed {seed}", f"--seeds {seeds}"]
    parts += [f"--minutes {minutes:g}"] if minutes is not None else []
    parts += [f"--scores {scores}"] if scores else []
    parts += [f"--controllers {controllers}"] if controllers else []
    parts += [f"--jobs {jobs}"] + ([f"--volume {volume}"] if volume else [])
    parts += [f"--oracle-samples {samples}"] if samples != OracleConfig().samples else []
    parts += [f"--config {config}"] if config is not None else []
    return " ".join(parts)


def _plot(path: Path, results: list[dict], out: Path) -> None:
    """Target, the default's and the oracle's o over time, the first seed, a panel each (others if absent)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = results[0]["seed"]
    mine = {r["controller"]: r for r in results if r["seed"] == first}
    shown = [c for c in ("default", "oracle") if c in mine] or list(mine)[:2]
    fig, axes = plt.subplots(len(shown), 1, figsize=(16, 2.6 * len(shown) + 0.6), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], shown, strict=True):
        r = mine[c]
        target, measured = np.asarray(r["series"]["target"]), np.asarray(r["series"]["measured"])
        t = np.arange(len(target)) / RATE
        asked = target > 0
        ax.vlines(t[asked], 0, target[asked], colors="k", linewidth=1.2, label="target o")
        ax.plot(t, measured, "C0" if c == "default" else "C2", linewidth=0.9, label=f"{c}: measured o")
        ax.set_ylabel("o")
        ax.set_ylim(0, max(2.0, float(np.nanmax(measured, initial=0)) + 0.1))
        ax.set_title(
            f"{c}: F1 {r['f1']:.2f}, score {r['score']:.3f}, volume error {r['volume_error']:.2f}, "
            f"{r['unrequested_per_min']:.1f} unrequested/min",
            fontsize=9,
            loc="left",
        )
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    start = results[0]["score_targets"]
    fig.suptitle(f"{path.name}, seed {first} (from {start['offset_s']:.1f} s into the score), lockstep", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
