"""Hits asked for over Zenoh (`dtxd target`): how close to the asked tick the measured sound peaks."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from dtxd.clients.client import request
from dtxd.config import Config, ZenohConfig
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.dtxnet.model import TYPES
from dtxd.experiments.evaluate import tick_series
from dtxd.experiments.metrics import match, onsets

TARGETS, QUICK_TARGETS = 20, 3
QUICK_TYPES = ("default",)
NEAR = 4  # steps: an onset further from an asked tick is not its hit
EVERY = 2.0  # s between asked hits, as the paper's Constant pattern
ZENOH = ZenohConfig(listen=("tcp/127.0.0.1:7452",))


def _one(model: str | None, n: int) -> dict:
    """One checkpoint (None: the daemon's default): n hits asked over Zenoh, 2 s apart, and where the onsets fell."""
    cfg = Config()
    model = model or cfg.daemon.model
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, model=model, pattern="off"), zenoh=ZENOH)
    daemon = Daemon(cfg, sim=True, seed=0)
    records: list = []
    daemon.tick_listeners.append(records.append)
    with running_in_thread(daemon):
        for _ in range(n):
            request(ZENOH, "sim", "cmd/target", {"volume": 1.0, "in": 1.0})
            time.sleep(EVERY)
    series = tick_series([r for r in records if r.mode == "run"])
    asked, hits = np.flatnonzero(series["target"] > 0), onsets(series["measured"])
    near = [hits[np.abs(hits - a) <= NEAR] - a for a in asked]
    offsets = [int(d[np.argmin(np.abs(d))]) for d in near if len(d)]
    return {
        "model": model,
        "asked": len(asked),
        "hit_within_1_step": len(match(asked, hits, 1)) / len(asked),
        "hit_within_2_steps": len(match(asked, hits, 2)) / len(asked),
        "onset_offset_steps": offsets,  # nearest onset to each asked tick, where one is within 4 steps
        "unrequested_hits": len(hits) - len(match(asked, hits, 2)),
    }


def run(quick: bool = False) -> dict:
    """The default controller and each shipped type drive the twin (pattern off), asked to hit every 2 s.

    Each hit is `dtxd target --volume 1 --in 1`. All run under the config's planner (`ready` by
    default); the default is `[daemon] model`.
    """
    types = QUICK_TYPES if quick else ("default", *TYPES)
    n = QUICK_TARGETS if quick else TARGETS
    return {
        "per_type": {t: _one(None if t == "default" else f"models/dtxnet-{t}.pt", n) for t in types},
        "planner": dataclasses.asdict(Config().planner),
        "targets": {"default_hit_within_1_step_min": 0.8},
    }
