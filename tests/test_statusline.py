"""The status line: its tally agrees with `dtxd eval`'s metrics, its numbers with the daemon's counters."""

from __future__ import annotations

import asyncio
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from dtxd.config import Config, DaemonConfig, ZenohConfig, load
from dtxd.daemon.service import Daemon
from dtxd.daemon.statusline import Tally, report
from dtxd.daemon.threaded import running_in_thread
from dtxd.experiments.evaluate import calibration_for, run_lockstep, tick_series
from dtxd.experiments.metrics import match
from dtxd.perception.task import onsets
from tests.support.loopback import free_port

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_the_tally_counts_as_the_eval_matches() -> None:
    cfg = load(MODELS / "sim.toml")
    calibration = calibration_for(cfg, MODELS, "type0")
    for targets in ("constant", "random"):
        records = run_lockstep(cfg, "type0", targets, 40.0, 3, MODELS, calibration, None, None)
        tally = Tally()
        for r in records:
            tally(r)
        series = tick_series(records)
        wanted, got = np.flatnonzero(series["target"] > 0), onsets(series["measured"])
        landed = len(match(wanted, got, 1))
        assert (tally.asked, tally.hits) == (len(wanted), len(got)) and tally.hits > 10
        assert tally.landed == landed and tally.unrequested == len(got) - landed


@pytest.mark.slow
def test_the_line_shows_the_daemons_counters(small_model: Path) -> None:
    zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = dataclasses.replace(Config(), daemon=DaemonConfig(model=str(small_model), pattern="constant"), zenoh=zcfg)
    daemon = Daemon(cfg, sim=True, seed=2)
    tally = Tally()
    daemon.tick_listeners.append(tally)
    seen: list[tuple[str, dict]] = []

    async def watch() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(5.5, stop.set)
        await report(daemon, tally, 1.0, stop, lambda text: seen.append((text, daemon.counters)))

    with running_in_thread(daemon):
        asyncio.run(watch())
    assert len(seen) >= 4
    for text, counters in seen:
        m = re.fullmatch(
            r"dtxd sim: (\w+) \| pattern constant \| asked (\d+), landed (\d+) \(\+-1 step\), unrequested (\d+) \| "
            r"overruns (\d+) \| compute p99 ([\d.]+) ms",
            text,
        )
        assert m, text
        assert m[1] == "run" and int(m[5]) == counters["overruns"]
        assert int(m[3]) <= int(m[2]) and int(m[2]) <= counters["ticks"] // 30 + 1  # a target every 2 s at most
    assert tally.hits == daemon.counters["hits"]  # the tally saw every tick the daemon counted
