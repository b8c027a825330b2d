"""`dtxd eval`: the paper's experiments on the twin, through the one control task.

Each controller runs for the same time with the same world seed and target sequence, under
Constant (o = 1 every 2 s) and Random (10 % of steps, U[0, 2]) targets, or a MIDI score's notes
(`score:FILE.mid[:PART]`, lockstep: `dtxd.experiments.score_targets`), for each seed. Two
clocks: lockstep (`--lockstep`: the task drives the MuJoCo world directly, deterministic per
seed, as fast as the machine allows) or real time (the daemon on the twins, through the
drivers; the final check). The controllers: the silent arm and Type 0 (baselines), the six
DTXNET types (the shipped checkpoints) under the paper's planner, `default` (what `dtxd run`
runs: [daemon] model under [planner]), and the oracle (lockstep only: it plans on the world).
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import cv2
import numpy as np
import torch

from dtxd import progress
from dtxd.config import Config
from dtxd.control.build import Policy, build_task, dtxnet_policy, world_robot
from dtxd.control.controllers import Babbling, Silent
from dtxd.control.robot import Observation, WorldRobot
from dtxd.control.task import Controller, LockstepClock, TickRecord
from dtxd.control.timeline import Pattern, make_pattern
from dtxd.control.trained import Trained, trained_settings
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.model import TYPES
from dtxd.experiments.eval_report import STRIP_FOR, plots, table
from dtxd.experiments.metrics import score
from dtxd.experiments.oracle import OracleConfig, OraclePolicy
from dtxd.experiments.score_targets import ScorePattern, is_score, parse_spec, score_targets
from dtxd.perception.task import SoundCalibration
from dtxd.versions import versions
from dtxd.view.recording import rrd_path

CONTROLLERS = ("silent", "type0", *TYPES, "default", "oracle")  # default: what `dtxd run` runs

METRICS = ("score", "precision", "recall", "f1", "volume_error", "unrequested_per_min")


def run_daemon_for(daemon: Daemon, seconds: float) -> None:
    """Run the daemon until it has controlled for `seconds`."""
    with running_in_thread(daemon):
        time.sleep(seconds)


def _is_dtxnet(name: str) -> bool:
    return name in TYPES or name == "default"


def _model(models: Path, name: str, cfg: Config) -> Path:
    """The checkpoint a controller runs; the baselines and the oracle take the 3+'s calibration from it.

    `default` is the daemon's own `[daemon] model`, wherever it is; the six types are in `models`.
    """
    if name == "default":
        return Path(cfg.daemon.model)
    return models / f"dtxnet-{name if name in TYPES else '3+'}.pt"


def _setup(cfg: Config, name: str) -> Config:
    """The config of a run: the six types run the paper's planner, `default` the config's [planner]."""
    if name == "default":
        return cfg
    return dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, preset="paper", quiet=1.0))


def _baseline(name: str, cfg: Config, seed: int) -> Controller | None:
    """The silent arm or Type 0; None for DTXNET (and the oracle)."""
    if name == "silent":
        return Silent(len(cfg.xm430.ids), cfg.control.T_control)
    if name == "type0":
        return Babbling(cfg.babble, seed, cfg.control.T_control)
    return None


def _policy(cfg: Config, name: str, seed: int, checkpoint, robot: WorldRobot, trained: Trained, oracle) -> Policy:
    """A DTXNET's policy, with what it was trained with as in the daemon; else the oracle's or a baseline's."""
    if checkpoint is not None:
        return dtxnet_policy(cfg, checkpoint)
    if name == "oracle":
        return Policy(OraclePolicy(robot, cfg, trained.calibration, oracle), trained)
    return Policy(_baseline(name, cfg, seed), trained)


def target_pattern(cfg: Config, targets: str, rate: float, seed: int, volume: str | None = None) -> Pattern:
    """The generator of a run's targets: constant, random, or a score's (velocity to o by `volume`, LOW:HIGH)."""
    if is_score(targets):
        return ScorePattern(score_targets(targets, rate, cfg.control.T_control, seed, volume))
    return make_pattern(targets, rate, seed)


def run_lockstep(
    cfg, name, targets, seconds, seed, models, calibration, oracle, frames, rerun=None, vary=False, volume=None
):
    """The tick records of one run on the world in lockstep; camera frames into `frames` for the strips.

    With `rerun` (a path) the run is also written there as an .rrd recording. With `vary` the
    world is the seed's varied twin (`sim.vary`), else the nominal one. `volume` (LOW:HIGH) maps
    a score's velocities to o, as `dtxd play --volume` does.
    """
    from dtxd.sim.vary import twin
    from dtxd.sim.world import World

    world = World(twin(seed, vary), seed=seed)
    checkpoint = Checkpoint(_model(models, name, cfg)) if _is_dtxnet(name) else None
    trained = trained_settings(cfg, checkpoint)  # a DTXNET runs with what it was trained with, as in the daemon
    trained = dataclasses.replace(trained, calibration=trained.calibration or calibration)
    robot = world_robot(cfg, world, trained)
    policy = _policy(cfg, name, seed, checkpoint, robot, trained, oracle)
    robot.render = policy.controller.needs_image or frames is not None or rerun is not None
    pattern = target_pattern(cfg, targets, trained.rate, seed, volume)
    task = build_task(cfg, robot, LockstepClock(), policy, pattern=pattern)
    records: list[TickRecord] = []

    def on_tick(rec: TickRecord, obs: Observation | None) -> None:
        records.append(rec)
        if frames is not None and obs is not None and obs.image is not None:
            frames.append(cv2.resize(obs.image, (160, 120), interpolation=cv2.INTER_AREA))

    task.listeners.append(on_tick)
    recording = _recording(rerun, name, targets, seed, cfg, wait=True)
    if recording is not None:
        task.listeners.append(recording)
    try:
        task.run(ticks=round(seconds * trained.rate))
    finally:
        world.close()
        if recording is not None:
            recording.close()
    return records


def run_realtime(cfg, name, targets, seconds, seed, models, frames, rerun=None):
    """The tick records of one run of the daemon on the twins in real time (and its .rrd, with `rerun`)."""
    if name == "oracle":
        raise ValueError("the oracle plans on the world itself: run it with --lockstep")
    if is_score(targets):
        raise ValueError(f"{targets}: score targets run with --lockstep (in real time: dtxd play on dtxd --sim)")
    cfg = dataclasses.replace(
        cfg, daemon=dataclasses.replace(cfg.daemon, model=str(_model(models, name, cfg)), pattern=targets)
    )
    controller = _baseline(name, cfg, seed)
    if controller is not None and cfg.sound.calibration() is None:  # the baselines take the 3+'s calibration
        cal = Checkpoint(_model(models, "3+", cfg)).calibration
        cfg = dataclasses.replace(cfg, sound=dataclasses.replace(cfg.sound, v_thre=cal.v_thre, v_ref=cal.v_ref))
    # An ephemeral loopback port: an eval never collides with a running dtxd, nor two evals.
    own = dataclasses.replace(cfg.zenoh, mode="peer", listen=("tcp/127.0.0.1:0",), connect=())
    cfg = dataclasses.replace(cfg, zenoh=own)
    daemon = Daemon(cfg, sim=True, seed=seed, controller=controller)
    records: list[TickRecord] = []

    def on_tick(rec: TickRecord) -> None:
        records.append(rec)
        if frames is not None and daemon.devices is not None:
            snap = daemon.devices.cache.snapshot(time.monotonic())
            if snap.frame is not None:
                frames.append(cv2.resize(snap.frame.value.image, (160, 120), interpolation=cv2.INTER_AREA))

    daemon.tick_listeners.append(on_tick)
    recording = _recording(rerun, name, targets, seed, cfg, wait=False)  # real time: never hold up the loop
    if recording is not None:
        daemon.observers.append(recording)
    try:
        run_daemon_for(daemon, seconds)
    finally:
        if recording is not None:
            recording.close()
    return records


def _recording(path: Path | None, name: str, targets: str, seed: int, cfg: Config, wait: bool):
    """The .rrd recording of one run at `path`; None without a path."""
    if path is None:
        return None
    from dtxd.view.recording import RunRecording

    return RunRecording(path, f"{name} under {targets} targets, seed {seed}", cfg.view, wait=wait)


def target_label(targets: str) -> str:
    """A target generation's name in file names: constant, random, or score-<file stem>[-<part>]."""
    return parse_spec(targets).label if is_score(targets) else targets


def rerun_name(name: str, targets: str, seed: int) -> str:
    """The file name (without .rrd) of one run's recording."""
    return f"{name}-{target_label(targets)}-seed{seed}"


def tick_series(running: list[TickRecord]) -> dict[str, np.ndarray]:
    """Target, measured and predicted o per tick from the records of a run.

    The target of tick k was the first of the horizon of tick k - 1, and so was the prediction for it.
    """
    first = [r.predicted[0] if r.predicted else np.nan for r in running[:-1]]
    return {
        "target": np.array([0.0] + [r.target[0] for r in running[:-1]]),
        "measured": np.array([r.measured for r in running], dtype=float),
        "predicted": np.array([np.nan, *first], dtype=float),
    }


def _for_json(series: dict[str, np.ndarray]) -> dict[str, list]:
    """Per-tick series at 4 decimals (o is good to about 1e-3), None for NaN."""
    return {k: [None if np.isnan(v) else round(float(v), 4) for v in x] for k, x in series.items()}


def calibration_for(cfg: Config, models: Path, name: str) -> SoundCalibration:
    """The baselines' and the oracle's calibration: the config's, else the 3+'s (a DTXNET has its own)."""
    return cfg.sound.calibration() or Checkpoint(_model(models, name, cfg)).calibration


def run_one(
    cfg, name, targets, seconds, seed, models, oracle, lockstep: bool, rerun=None, vary=False, volume=None, film=False
) -> dict:
    """One controller under one target generation and seed: its scores, per-tick series and, if `film`, frames.

    With `rerun` (a path) the run is also written there as an .rrd recording; with `vary` it runs
    on the seed's varied twin (lockstep only), whose drawn parameters its record keeps. `volume`
    maps a score's velocities to o (LOW:HIGH; play's default without it).
    """
    from dtxd.sim.vary import drawn, twin

    frames: list | None = [] if film else None
    cfg = _setup(cfg, name)
    if lockstep:
        calibration = calibration_for(cfg, models, name)
        records = run_lockstep(
            cfg, name, targets, seconds, seed, models, calibration, oracle, frames, rerun, vary, volume
        )
    else:
        records = run_realtime(cfg, name, targets, seconds, seed, models, frames, rerun)
    running = [r for r in records if r.mode == "run"]
    series = tick_series(running)
    compute = np.array([r.compute_ms for r in running])
    rate = 1.0 / float(np.median(np.diff([r.t for r in running])))  # the rate the run had, the model's
    s = score(series["target"], series["measured"], rate, cfg.control.alpha)
    model = _model(models, name, cfg) if _is_dtxnet(name) else None
    return {
        "controller": name,
        "targets": targets,
        "seed": seed,
        "clock": "lockstep" if lockstep else "real time",
        "model": model.name if model else ("the MuJoCo world" if name == "oracle" else None),
        "model_sha256": file_hash(model) if model else None,
        "planner": dataclasses.asdict(cfg.planner) if model else None,
        "trained_on_steps": sum(d["steps"] for d in Checkpoint(model).data["datasets"]) if model else None,
        "world": drawn(twin(seed, vary)) if vary else None,  # the varied twin's parameters; None: the nominal twin
        "score_targets": _score_summary(cfg, targets, rate, seed, volume),  # None unless a score's
        "ticks": len(running),
        "overruns": records[-1].overruns if records else 0,
        "latency_ms_p50": float(np.median(compute)),
        "latency_ms_p99": float(np.percentile(compute, 99)),
        **s.as_dict(),
        "series": series,
        "_frames": frames or [],
    }


def _score_summary(cfg: Config, targets: str, rate: float, seed: int, volume: str | None) -> dict | None:
    """A score run's file, part, strikes kept and dropped, and the seed's offset into it; None otherwise."""
    if not is_score(targets):
        return None
    return score_targets(targets, rate, cfg.control.T_control, seed, volume).summary()


def _timed(args: tuple, film: bool, threads: int) -> dict:
    """run_one on one torch thread, as in the daemon (more threads only spin on a small machine), timed."""
    torch.set_num_threads(threads)
    t0 = time.monotonic()
    r = run_one(*args, film=film)
    r["wall_s"] = time.monotonic() - t0
    return r


def _report(bar, i: int, n: int, r: dict) -> None:
    """Run i of n's line above the progress bar (printed off a terminal too: it is a result); the bar moves on."""
    bar.write(
        f"eval [{i}/{n}] {r['controller']} under {r['targets']} targets, seed {r['seed']}: "
        f"score {r['score']:.4f}  F1 {r['f1']:.2f}  hits {r['n_hits']}  targets {r['n_targets']}"
        f"  ({r['wall_s']:.1f} s)",
        file=sys.stderr,
    )
    bar.update()


def _run_all(todo: list[tuple], films: list[bool], jobs: int, threads: int) -> list[dict]:
    """The results of every run, in order; with jobs > 1 in a pool of fresh processes, costliest first."""
    with progress.bars(), progress.bar(len(todo), "eval", "run") as bar:
        return _run_with(todo, films, jobs, threads, bar)


def _run_with(todo: list[tuple], films: list[bool], jobs: int, threads: int, bar) -> list[dict]:
    if jobs == 1:
        results = []
        for i, (args, film) in enumerate(zip(todo, films, strict=True), 1):
            results.append(_timed(args, film, threads))
            _report(bar, i, len(todo), results[-1])
        return results
    cost = {"oracle": 0, "default": 1, **{t: 1 if t[0] != "1" else 2 for t in TYPES}}  # slowest first
    order = sorted(range(len(todo)), key=lambda k: cost.get(todo[k][1], 3))
    done: dict[int, dict] = {}
    # spawn, not fork: the parent may hold an OpenGL context and torch's threads
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_timed, todo[k], films[k], threads): k for k in order}
        for i, future in enumerate(as_completed(futures), 1):
            done[futures[future]] = future.result()
            _report(bar, i, len(todo), done[futures[future]])
    return [done[k] for k in range(len(todo))]


def _rerun_paths(rerun: str | None, out: Path, runs: list[tuple]) -> list[Path | None]:
    """Each run's .rrd path under `--rerun` (None each without it); a single .rrd file takes one run only."""
    if rerun is None:
        return [None] * len(runs)
    if rerun.endswith(".rrd") and len(runs) > 1:
        raise ValueError(f"--rerun {rerun}: a file holds one run and this eval has {len(runs)}; give a folder")
    return [rrd_path(rerun, out / "rerun", rerun_name(*run)) for run in runs]


def summarise(results: list[dict]) -> list[dict]:
    """One row per controller and target generation: each metric's mean and standard deviation over seeds."""
    rows = []
    for key in dict.fromkeys((r["controller"], r["targets"]) for r in results):
        runs = [r for r in results if (r["controller"], r["targets"]) == key]
        row = {"controller": key[0], "targets": key[1], "seeds": [r["seed"] for r in runs], "clock": runs[0]["clock"]}
        for m in METRICS:
            values = np.array([r[m] for r in runs], dtype=float)
            ok = values[np.isfinite(values)]
            row[m] = float(ok.mean()) if len(ok) else float("nan")
            row[f"{m}_std"] = float(ok.std()) if len(ok) else float("nan")
        row["latency_ms_p50"] = float(np.median([r["latency_ms_p50"] for r in runs]))
        row["latency_ms_p99"] = float(np.max([r["latency_ms_p99"] for r in runs]))
        row["overruns"] = int(sum(r["overruns"] for r in runs))
        rows.append(row)
    return rows


def evaluate(
    cfg: Config,
    controllers: list[str],
    targets: list[str],
    minutes: float,
    seeds: list[int],
    out: Path,
    models: Path,
    oracle: OracleConfig | None = None,
    lockstep: bool = False,
    jobs: int = 1,
    rerun: str | None = None,
    vary: bool = False,
    volume: str | None = None,
) -> list[dict]:
    """Every controller under every target generation and seed; writes the table, JSON and plots.

    `jobs` > 1 runs that many lockstep runs side by side, in processes of their own: a lockstep
    run does not depend on the machine's load, so its numbers are the same either way. With
    `rerun` each run is also recorded as an .rrd: into that folder ('': out/rerun/), or into
    that file when there is one run. With `vary` each seed runs on its varied twin (`sim.vary`).
    `volume` (LOW:HIGH) maps the velocities of score targets to o, as `dtxd play --volume`.
    """
    if not 0 < minutes < math.inf:  # also refuses nan: -1 or 0 minutes would make no run to score
        raise ValueError(f"--minutes must be a positive number of minutes, got {minutes}")
    if jobs < 1 or (jobs > 1 and not lockstep):
        raise ValueError(f"--jobs must be 1 in real time (runs would load each other) and >= 1, got {jobs}")
    if vary and not lockstep:
        raise ValueError("--vary varies the lockstep twin: run it with --lockstep (the daemon's twins are nominal)")
    scores = [g for g in targets if is_score(g)]
    if scores and not lockstep:
        raise ValueError(f"{scores[0]}: score targets run with --lockstep (in real time: dtxd play on dtxd --sim)")
    for g in scores:  # a file or part that cannot be played is named before any run
        score_targets(g, cfg.collect.rate, cfg.control.T_control, seeds[0], volume)
    out.mkdir(parents=True, exist_ok=True)
    oracle = oracle or OracleConfig(seed=seeds[0])
    if "oracle" in controllers:
        oracle.check(cfg.control)  # before the other runs, not after them
        if not lockstep:
            raise ValueError("the oracle plans on the world itself: run it with --lockstep")
    started = time.monotonic()
    runs = [(c, g, s) for g in targets for c in controllers for s in seeds]
    rrds = _rerun_paths(rerun, out, runs)
    todo = [
        (cfg, c, g, minutes * 60.0, s, models, dataclasses.replace(oracle, seed=s), lockstep, rrd, vary, volume)
        for (c, g, s), rrd in zip(runs, rrds, strict=True)
    ]
    films = [(c, g) in STRIP_FOR and s == seeds[0] for c, g, s in runs]  # the strips show the first seed only
    results = _run_all(todo, films, jobs, cfg.daemon.threads)
    rows = summarise(results)
    (out / "results.md").write_text(table(rows))
    plots(rows, results, out)
    public = [{k: v for k, v in r.items() if not k.startswith("_") and k != "series"} for r in results]
    series = {f"{r['controller']}/{r['targets']}/{r['seed']}": _for_json(r["series"]) for r in results}
    (out / "series.json").write_text(json.dumps(series, separators=(",", ":")) + "\n")
    doc = {
        "seeds": seeds,
        "minutes": minutes,
        "clock": "lockstep" if lockstep else "real time",
        "vary": vary,  # each run's drawn twin is in its "world"
        "volume": volume,  # a score's velocities to o, LOW:HIGH (None: play's default)
        "wall_s": time.monotonic() - started,
        "jobs": jobs,
        "wall_s_by_controller": {c: sum(r["wall_s"] for r in results if r["controller"] == c) for c in controllers},
        "oracle": dataclasses.asdict(oracle),
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=list)),
        "versions": versions(),
        "summary": rows,
        "results": public,
    }
    (out / "results.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    return results
