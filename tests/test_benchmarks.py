"""The benchmark runner runs and writes JSON with the machine, versions and figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import sim_speed
from benchmarks.__main__ import main


def test_sim_speed_reports_realtime_multiples() -> None:
    r = sim_speed.run(quick=True)
    assert r["periods"] == sim_speed.QUICK_PERIODS
    assert r["physics_x_realtime"] > r["with_frame_x_realtime"] > 0
    assert r["frame_640x480_ms_median"] > 0


@pytest.mark.batch
def test_runner_writes_one_json_with_machine_and_versions(tmp_path: Path) -> None:
    out = tmp_path / "results.json"
    assert main(["sim_speed", "--quick", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["quick"] is True
    assert data["sim_speed"]["physics_x_realtime"] > 0
    assert data["versions"]["mujoco"]
    assert data["machine"]["cores"] >= 1


def test_runner_names_an_unknown_benchmark() -> None:
    with pytest.raises(SystemExit):
        main(["warp_drive"])


@pytest.mark.slow
@pytest.mark.batch  # its figures are checked for consistency, not bounded
def test_collect_wall_times_a_lockstep_collection_that_writes_every_step() -> None:
    from benchmarks import collect_wall

    r = collect_wall.run(quick=True)
    assert r["steps"] == r["steps_written"] == 450
    assert r["wall_s"] > 0 and r["times_real_time"] == pytest.approx(30.0 / r["wall_s"])
    assert r["camera_workers"] == 2 and r["camera_in_the_loop_wall_s"] > 0


@pytest.mark.batch
def test_the_soak_names_each_overrun_tick_and_the_gc_passes_within_it() -> None:
    import gc
    import types

    from benchmarks.daemon_soak import _GcPauses, _overrun_ticks

    pauses = _GcPauses()
    gc.callbacks.append(pauses)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(pauses)
    assert pauses.spans and pauses.spans[-1][2] == 2  # a full pass, timed
    # Ticks 0-4 ending 0.1 s apart; the loop counts tick 1's and tick 3's overruns in the next record.
    records = [types.SimpleNamespace(tick=k, overruns=n, compute_ms=10.0 * k) for k, n in enumerate([0, 0, 1, 1, 3])]
    ended = [0.1, 0.2, 0.3, 0.4, 0.5]
    pauses.spans = [(0.15, 0.18, 2), (0.32, 0.33, 0)]  # the first within tick 1, the second within tick 3
    assert _overrun_ticks(records, ended, pauses) == [
        {"tick": 1, "compute_ms": 10.0, "gc_ms": [30.0]},
        {"tick": 3, "compute_ms": 30.0, "gc_ms": [10.0]},
    ]
