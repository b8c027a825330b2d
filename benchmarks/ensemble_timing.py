"""Two arms over a router: how far apart their onsets of shared notes land, how well each daemon
measures the player's clock, and what the router adds to a target's latency against a direct peer."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from benchmarks.fleet import OFFSETS, PERIOD, Fleet, part_result, play, running_fleet, spread
from benchmarks.loopback import free_port, listening, wait_for
from dtxd.clients.client import status_all
from dtxd.config import ZenohConfig
from dtxd.transport import session_config
from dtxd.wire import dumps

BARS, QUICK_BARS = 15, 3
ASKS, QUICK_ASKS = 100, 10  # targets asked, one after another, for the latency
AHEAD = 30.0  # s: the asked hits lie past the benchmark, and each is cleared after


def _ms(values: list[float]) -> dict:
    """Median, 95th percentile and worst of |values| in ms."""
    a = 1e3 * np.abs(np.asarray(values))
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "worst_ms": float(a.max())}


def target_latency(session: zenoh.Session, robot: str, asks: int) -> dict:
    """Round trips of `cmd/target` gets (the daemon's reply back), each hit cleared again."""
    took = []
    for k in range(asks):
        payload = dumps({"sender": "ensemble-bench", "volume": 1.0, "at": time.time() + AHEAD + k})
        t0 = time.perf_counter()
        replies = [r for r in session.get(f"dtxd/{robot}/cmd/target", payload=payload, timeout=5.0) if r.ok]
        took.append(time.perf_counter() - t0)
        if not replies:
            raise RuntimeError(f"dtxd/{robot}/cmd/target did not answer within 5 s")
    list(session.get(f"dtxd/{robot}/cmd/clear", payload=dumps({"sender": "ensemble-bench"}), timeout=5.0))
    return _ms(took)


def _offsets(fleet: Fleet) -> dict:
    """Each daemon's clock offset as `dtxd status --all` measures it, against the injected one."""
    rows = {r["robot"]: r for r in status_all(fleet.zenoh)}
    return {
        robot: {
            "injected_s": injected,
            "measured_s": rows[robot]["offset"],
            "error_ms": 1e3 * abs(rows[robot]["offset"] - injected),
            "uncertainty_ms": 1e3 * rows[robot]["uncertainty"],
        }
        for robot, injected in OFFSETS.items()
    }


def _fleet_run(folder: Path, bars: int, asks: int) -> dict:
    with running_fleet(folder) as fleet:
        offsets = _offsets(fleet)
        routed = target_latency(fleet.session, "arm1", asks)
        p = play(fleet, folder, bars)
    results = {robot: part_result(p, robot) for robot in OFFSETS}
    apart = spread(results)
    return {
        "f1": {robot: r.f1 for robot, r in results.items()},
        "overruns_in_play": {robot: p.seen.overruns(robot, *p.window) for robot in OFFSETS},
        "shared_notes_landed_on_both": len(apart),
        "onset_spread": {**_ms(apart), "mean_ms": float(1e3 * np.mean(apart)) if apart else None},
        "within_1_tick": sum(abs(d) < 1.5 * PERIOD for d in apart) / max(1, len(apart)),
        "clock_offsets": offsets,
        "play_synced_s": p.synced,
        "target_latency_router": routed,
    }


def _direct(folder: Path, asks: int) -> dict:
    """The same round trips to a daemon (a process, as in the fleet) that the client reaches as a peer."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = folder / "direct.toml"
    cfg.write_text(
        f'[daemon]\npattern = "off"\nstate_dir = "{folder / "state"}"\n[d435]\nenabled = false\n'
        f'[zenoh]\nlisten = ["{endpoint}"]\n'
    )
    with (folder / "direct.log").open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "dtxd.cli", "run", "--sim", "--config", str(cfg)], stderr=log)
    try:
        if not wait_for(lambda: listening(port), 120):
            raise RuntimeError(f"the direct daemon did not listen: {(folder / 'direct.log').read_text()[-1500:]}")
        zcfg = ZenohConfig(mode="client", connect=(endpoint,))
        with zenoh.open(session_config(zcfg, client=True)) as s:
            if not wait_for(lambda: _in_run(s), 120):
                raise RuntimeError(f"the direct daemon did not start: {(folder / 'direct.log').read_text()[-1500:]}")
            return target_latency(s, "sim", asks)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def _in_run(session: zenoh.Session) -> bool:
    """Whether the daemon `sim` answers its status in mode run."""
    for r in session.get("dtxd/sim/status", timeout=2.0):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes()).get("mode") == "run"
    return False


def run(quick: bool = False) -> dict:
    """The two-part score of benchmarks/fleet.py on arm1 and arm2 (arm2's clock +0.3 s), through a router."""
    bars, asks = (QUICK_BARS, QUICK_ASKS) if quick else (BARS, ASKS)
    with tempfile.TemporaryDirectory() as folder:
        out = _fleet_run(Path(folder), bars, asks)
        out["target_latency_direct"] = _direct(Path(folder), asks)
    out["router_adds_ms"] = out["target_latency_router"]["median_ms"] - out["target_latency_direct"]["median_ms"]
    out.update({"bars": bars, "asks": asks, "targets": {"within_1_tick_min": 1.0, "clock_error_ms_max": 5.0}})
    return out
