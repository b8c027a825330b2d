"""A long `dtxd --sim` run at 15 Hz: overruns, slack, compute, sensor-to-command latency, CPU use, soft limits."""

from __future__ import annotations

import dataclasses
import gc
import os
import time

import numpy as np

from dtxd.config import Config
from dtxd.daemon.service import Daemon
from dtxd.experiments.evaluate import run_daemon_for

MINUTES, QUICK_MINUTES = 10.0, 0.25


class _GcPauses:
    """A gc callback: the (start, end, generation) of every collection, in monotonic s."""

    def __init__(self) -> None:
        self.spans: list[tuple[float, float, int]] = []
        self._start = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._start = time.monotonic()
        else:
            self.spans.append((self._start, time.monotonic(), info["generation"]))


def _overrun_ticks(records: list, ended: list[float], pauses: _GcPauses) -> list[dict]:
    """Each tick that ran past its deadline: its compute, and the collections that ran within it.

    The loop counts an overrun after the tick's listeners, so it shows in the next tick's record.
    """
    out = []
    for j in range(1, len(records) - 1):
        if records[j + 1].overruns > records[j].overruns:
            gcs = [round(1e3 * (b - a), 1) for a, b, _ in pauses.spans if a < ended[j] and b > ended[j - 1]]
            out.append({"tick": records[j].tick, "compute_ms": records[j].compute_ms, "gc_ms": gcs})
    return out


def run(quick: bool = False) -> dict:
    """The daemon on the twin with the Random pattern and the default controller, for 10 minutes.

    Random targets swing the arm the most, so they test the soft limits hardest.
    """
    minutes = QUICK_MINUTES if quick else MINUTES
    cfg = Config()
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, pattern="random"))
    daemon = Daemon(cfg, sim=True, seed=0)
    records: list = []
    ended: list[float] = []  # monotonic s at which each tick's listeners ran: the tick's end
    daemon.tick_listeners.append(lambda record: (records.append(record), ended.append(time.monotonic())))
    pauses = _GcPauses()
    cpu0, wall0 = os.times(), time.monotonic()
    exits = []
    gc.callbacks.append(pauses)
    try:
        run_daemon_for(daemon, minutes * 60.0)
    except Exception as exc:  # the figure to report: the daemon must never end by itself
        exits.append(repr(exc))
    finally:
        gc.callbacks.remove(pauses)
    cpu1, wall = os.times(), time.monotonic() - wall0
    slack = np.array([r.slack_ms for r in records])
    compute = np.array([r.compute_ms for r in records])
    latency = np.array([r.sensor_to_command_ms for r in records if r.sensor_to_command_ms is not None])
    return {
        "minutes": minutes,
        "ticks": len(records),
        "overruns": records[-1].overruns if records else None,
        "slack_ms_p1": float(np.percentile(slack, 1)),
        "slack_ms_median": float(np.median(slack)),
        "compute_ms_p50": float(np.median(compute)),
        "compute_ms_p99": float(np.percentile(compute, 99)),
        "sensor_to_command_ms_p50": float(np.median(latency)),
        "sensor_to_command_ms_p99": float(np.percentile(latency, 99)),
        "cpu_percent_of_one_core": 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / wall,
        "pattern": "random",
        "controller": daemon.controller.name,
        "model": cfg.daemon.model,
        "planner": dataclasses.asdict(cfg.planner),
        "worst_soft_limit_excursion_rad": daemon.counters["worst_excursion_rad"],
        "bus_error_ticks": daemon.counters["error_ticks"],
        "driver_restarts": daemon.counters["restarts"],
        "commands_braked": daemon.safety.braked,
        "daemon_exits": exits,
        "modes": {m: sum(r.mode == m for r in records) for m in {r.mode for r in records}},
        "worst_excursion_rad_by_mode": {
            m: max(r.excursion_rad for r in records if r.mode == m) for m in {r.mode for r in records}
        },
        "ticks_past_soft_limit": sum(r.excursion_rad > 0 for r in records),
        "overrun_ticks": _overrun_ticks(records, ended, pauses),
        "gc_passes": len(pauses.spans),
        "gc_pause_ms_max": max((1e3 * (b - a) for a, b, _ in pauses.spans), default=0.0),
        "note": (
            "world, three twins, drivers, DTXNET and Zenoh in one process; CPU includes the twins. Sensor to"
            " command: from the capture of the camera frame a command was computed from to its write, one"
            " period later by design (u_opt(i=1))"
        ),
        "targets": {
            "overruns_max": 2,
            "compute_ms_p99_max": 40.0,
            "worst_soft_limit_excursion_rad_max": 0.1,
            "daemon_exits": 0,
        },
    }
