"""`dtxd eval`: the paper's experiments on the twin, through the daemon's own control loop.

Each controller runs the daemon on the twin in real time for the same time, with the same
world seed and the same target sequence: Constant (o = 1 every 2 s) and Random (10 % of
steps, U[0, 2]). Type 0 is the random torque of data collection; the six types are the
shipped checkpoints. Every tick is recorded; the metrics are those of `dtxd.metrics`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from dtxd.config import Config
from dtxd.daemon import Daemon, running_in_thread
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.model import TYPES
from dtxd.metrics import score
from dtxd.oracle import OracleConfig, run_oracle
from dtxd.random_control import RandomController
from dtxd.versions import versions

CONTROLLERS = ("type0", *TYPES, "oracle")
TARGETS = ("constant", "random")
STRIP_FOR = (("1-", "constant"), ("3+", "constant"), ("oracle", "constant"))  # time plots; frames where filmed


def run_daemon_for(daemon: Daemon, seconds: float) -> None:
    """Run the daemon until it has controlled for `seconds`."""
    with running_in_thread(daemon):
        time.sleep(seconds)


def _daemon_run(cfg: Config, controller: str, targets: str, seconds: float, seed: int, model: Path):
    """Records (and, for the frame strips, camera frames) of one run of the daemon on the twin."""
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, model=str(model), pattern=targets))
    daemon = Daemon(cfg, sim=True, seed=seed)
    if controller == "type0":
        daemon.controller = RandomController(cfg.babble, seed, cfg.control.T_control)
    records, frames = [], []
    keep_frames = (controller, targets) in STRIP_FOR

    def on_tick(rec: dict) -> None:
        records.append(dict(rec))
        if keep_frames and daemon.devices is not None:
            snap = daemon.devices.cache.snapshot(time.monotonic())
            if snap.frame is not None:
                frames.append(cv2.resize(snap.frame.value.image, (160, 120), interpolation=cv2.INTER_AREA))

    daemon.tick_listeners.append(on_tick)
    run_daemon_for(daemon, seconds)
    return records, frames


def tick_series(running: list[dict]) -> dict[str, np.ndarray]:
    """Target, measured and predicted o per tick from the control records of a run.

    The target of tick k was the first of the horizon published at tick k - 1, and so was the
    prediction for it.
    """
    first = [r["predicted"][0] if r["predicted"] else np.nan for r in running[:-1]]
    return {
        "target": np.array([0.0] + [r["target"][0] for r in running[:-1]]),
        "measured": np.array([r["measured"] for r in running], dtype=float),
        "predicted": np.array([np.nan, *first], dtype=float),
    }


def _for_json(series: dict[str, np.ndarray]) -> dict[str, list]:
    """Per-tick series at 4 decimals (o is good to about 1e-3), None for NaN."""
    return {k: [None if np.isnan(v) else round(float(v), 4) for v in x] for k, x in series.items()}


def run_one(
    cfg: Config, controller: str, targets: str, seconds: float, seed: int, models: Path, oracle: OracleConfig
) -> dict:
    """One controller under one target generation: per-tick records and its scores."""
    # Type 0 and the oracle use no DTXNET; the 3+ checkpoint still gives the daemon its calibration.
    model = models / f"dtxnet-{controller if controller in TYPES else '3+'}.pt"
    if controller == "oracle":
        calibration = cfg.sound.calibration() or Checkpoint(model).calibration
        records, frames = run_oracle(cfg, calibration, targets, seconds, seed, oracle), []
    else:
        records, frames = _daemon_run(cfg, controller, targets, seconds, seed, model)
    running = [r for r in records if r["mode"] == "run"]
    series = tick_series(running)
    compute = np.array([r["compute_ms"] for r in running])
    s = score(series["target"], series["measured"], cfg.collect.rate, cfg.control.alpha)
    return {
        "controller": controller,
        "targets": targets,
        "model": "the MuJoCo world" if controller == "oracle" else model.name,
        "model_sha256": None if controller == "oracle" else file_hash(model),
        "ticks": len(running),
        "overruns": records[-1]["overruns"] if records else 0,
        "latency_ms_p50": float(np.median(compute)),
        "latency_ms_p99": float(np.percentile(compute, 99)),
        **s.as_dict(),
        "series": series,
        "_frames": frames,
    }


def _table(results: list[dict]) -> str:
    cols = ("controller", "targets", "score", "precision", "recall", "F1", "volume error", "unrequested/min")
    cols += ("p50 ms", "p99 ms", "overruns")
    rows = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in results:
        rows.append(
            f"| {r['controller']} | {r['targets']} | {r['score']:.4f} | {r['precision']:.2f} | {r['recall']:.2f} | "
            f"{r['f1']:.2f} | {r['volume_error']:.2f} | {r['unrequested_per_min']:.1f} | {r['latency_ms_p50']:.1f} | "
            f"{r['latency_ms_p99']:.1f} | {r['overruns']} |"
        )
    return "\n".join(rows) + "\n"


def _plots(results: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    names = list(dict.fromkeys(r["controller"] for r in results))
    width = 0.4
    for k, gen in enumerate(TARGETS):
        vals = [
            next((r["score"] for r in results if r["controller"] == n and r["targets"] == gen), np.nan) for n in names
        ]
        bars = ax.bar(np.arange(len(names)) + (k - 0.5) * width, vals, width, label=gen)
        ax.bar_label(bars, fmt="%.3f", fontsize=7)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylabel("average L_o^control (lower is better)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "scores.png", dpi=100)
    plt.close(fig)
    for r in results:
        if (r["controller"], r["targets"]) not in STRIP_FOR:
            continue
        series = r["series"]
        t = np.arange(len(series["target"])) / 15.0
        fig, ax = plt.subplots(figsize=(11, 3.5))
        ax.plot(t, series["target"], "k", drawstyle="steps-mid", label="target")
        ax.plot(t, series["predicted"], "r", alpha=0.7, label="predicted (1 step ahead)")
        ax.plot(t, series["measured"], "C0", label="measured")
        ax.set_xlim(0, min(20.0, t[-1] if len(t) else 1))
        ax.set_xlabel("time (s)")
        ax.set_ylabel("task state o")
        name = "the oracle" if r["controller"] == "oracle" else f"type {r['controller']}"
        ax.set_title(f"{name}, {r['targets']} targets")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / f"control-{r['controller']}-{r['targets']}.png", dpi=100)
        plt.close(fig)
        frames, hits = r["_frames"], np.flatnonzero(series["measured"] > 0)
        if len(frames) >= 10:
            centre = int(hits[0]) if len(hits) else len(frames) // 2
            start = min(max(0, centre - 5), len(frames) - 10)
            strip = np.hstack(frames[start : start + 10])
            cv2.imwrite(
                str(out / f"frames-{r['controller']}-{r['targets']}.png"), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)
            )


def evaluate(
    cfg: Config,
    controllers: list[str],
    targets: list[str],
    minutes: float,
    seed: int,
    out: Path,
    models: Path,
    oracle: OracleConfig | None = None,
) -> list[dict]:
    """Every controller under every target generation; writes the table, JSON and plots."""
    out.mkdir(parents=True, exist_ok=True)
    oracle = oracle or OracleConfig(seed=seed)
    if "oracle" in controllers:
        oracle.check(cfg.control)  # before the other runs, not after them
    results, started = [], time.monotonic()
    runs = [(c, g) for g in targets for c in controllers]
    for i, (c, g) in enumerate(runs, 1):
        print(f"eval [{i}/{len(runs)}] {c} under {g} targets, {minutes:g} min ...", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        r = run_one(cfg, c, g, minutes * 60.0, seed, models, oracle)
        r["wall_s"] = time.monotonic() - t0
        summary = f"score {r['score']:.4f}  F1 {r['f1']:.2f}  hits {r['n_hits']}  targets {r['n_targets']}"
        print(f"  {summary}", file=sys.stderr)
        results.append(r)
    (out / "results.md").write_text(_table(results))
    _plots(results, out)
    public = [{k: v for k, v in r.items() if not k.startswith("_") and k != "series"} for r in results]
    series = {f"{r['controller']}/{r['targets']}": _for_json(r["series"]) for r in results}
    (out / "series.json").write_text(json.dumps(series, separators=(",", ":")) + "\n")
    doc = {
        "seed": seed,
        "minutes": minutes,
        "wall_s": time.monotonic() - started,
        "oracle": dataclasses.asdict(oracle),
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=list)),
        "versions": versions(),
        "results": public,
    }
    (out / "results.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    return results
