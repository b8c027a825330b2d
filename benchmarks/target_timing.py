"""Hits asked for over Zenoh (`dtxd target`): how close to the asked tick the measured sound peaks."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from dtxd.bridge import ZenohConfig
from dtxd.client import request
from dtxd.config import Config
from dtxd.daemon import Daemon, running_in_thread
from dtxd.metrics import match, onsets

TARGETS, QUICK_TARGETS = 20, 3
EVERY = 2.0  # s between asked hits, as the paper's Constant pattern
ZENOH = ZenohConfig(listen=("tcp/127.0.0.1:7452",))


def run(quick: bool = False) -> dict:
    """The daemon on the twin (pattern off, shipped 3+); one `dtxd target --volume 1 --in 1` every 2 s."""
    cfg = Config()
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, pattern="off"), zenoh=ZENOH)
    daemon = Daemon(cfg, sim=True, seed=0)
    records: list[dict] = []
    daemon.tick_listeners.append(records.append)
    n = QUICK_TARGETS if quick else TARGETS
    with running_in_thread(daemon):
        for _ in range(n):
            request(ZENOH, "sim", "cmd/target", {"volume": 1.0, "in": 1.0})
            time.sleep(EVERY)
    running = [r for r in records if r["mode"] == "run"]
    # The target of tick k is the first of the horizon published at tick k - 1 (as in dtxd eval).
    target = np.array([0.0] + [r["target"][0] for r in running[:-1]])
    measured = np.array([r["measured"] for r in running])
    asked, hits = np.flatnonzero(target > 0), onsets(measured)
    offsets = [int(hits[np.argmin(np.abs(hits - a))] - a) for a in asked if len(hits)]
    return {
        "model": cfg.daemon.model,
        "asked": len(asked),
        "hit_within_1_step": len(match(asked, hits, 1)) / len(asked),
        "hit_within_2_steps": len(match(asked, hits, 2)) / len(asked),
        "nearest_onset_offset_steps": offsets,
        "unrequested_hits": len(hits) - len(match(asked, hits, 2)),
        "targets": {"hit_within_2_steps_min": 1.0},
    }
