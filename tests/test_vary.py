"""Varied twins (`--vary`): a seed's parameters within their ranges, in the physics, and the nominal twin untouched."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dtxd.cli import main
from dtxd.config import Config
from dtxd.dataset import open_run
from dtxd.experiments.evaluate import run_one
from dtxd.sim.params import WorldParams
from dtxd.sim.vary import KNOBS, drawn, varied
from dtxd.sim.world import World

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"


def test_a_seed_draws_the_same_twin_each_time_and_another_seed_another_within_the_ranges() -> None:
    first, again, other = drawn(varied(0)), drawn(varied(0)), drawn(varied(1))
    assert first == again
    assert all(first[k] != other[k] for k in first), (first, other)
    for values in (first, other, *(drawn(varied(s)) for s in range(2, 20))):
        for knob in KNOBS:
            assert knob.low <= values[knob.name] <= knob.high, (knob.name, values[knob.name])
    nominal = drawn(WorldParams())
    assert any(first[k] != nominal[k] for k in first) and set(first) == set(nominal)


def test_the_drawn_parameters_are_the_physics_of_the_varied_world() -> None:
    params = varied(3)
    world = World(params, seed=3)
    try:
        m = world.model
        assert m.joint("shoulder").damping[0] == params.servo.damping
        assert m.joint("elbow").frictionloss[0] == params.servo.frictionloss
        assert m.joint("link2_flex0").stiffness[0] == pytest.approx(params.link2.hinge_stiffness, rel=1e-5)
        assert m.joint("link1_flex0").stiffness[0] != pytest.approx(WorldParams().link1.hinge_stiffness)
        np.testing.assert_allclose(m.body("drum").pos, params.drum.head_centre)
        # At rest: the torque reads the current sensors' noise, the microphone the room's.
        torques = []
        for _ in range(30):
            world.step((0.0, 0.0))
            torques.append(world.joint_state().torque - world.data.actuator_force)
        assert np.std(torques) == pytest.approx(params.servo.current_noise, rel=0.3)
        assert np.std(world.pull_audio()) == pytest.approx(params.sound.room_noise, rel=0.1)
    finally:
        world.close()


def test_the_nominal_twin_replays_the_shipped_runs_tick_for_tick() -> None:
    # The shipped Type 0 run was made before the twin could vary: without --vary nothing moved.
    shipped = json.loads((ROOT / "docs/results/series.json").read_text())["type0/random/0"]["measured"]
    for vary in ({}, {"vary": False}):
        r = run_one(Config(), "type0", "random", 10.0, 0, MODELS, None, True, **vary)
        assert r["world"] is None
        assert np.round(r["series"]["measured"], 4).tolist() == shipped[: r["ticks"]]


def test_vary_runs_on_the_seeds_twin_and_records_it() -> None:
    nominal = run_one(Config(), "type0", "random", 20.0, 0, MODELS, None, True)
    r = run_one(Config(), "type0", "random", 20.0, 0, MODELS, None, True, vary=True)
    assert r["world"] == drawn(varied(0))
    assert not np.array_equal(r["series"]["measured"], nominal["series"]["measured"])


def test_vary_needs_the_lockstep_twin(tmp_path: Path, capsys) -> None:
    assert main(["eval", "--vary", "--controllers", "silent", "--out", str(tmp_path / "eval")]) == 78
    assert "--vary varies the lockstep twin" in capsys.readouterr().err
    assert main(["collect", "--sim", "--vary", "--steps", "5", "--out", str(tmp_path / "x.zarr")]) == 78
    assert "--vary varies the lockstep twin" in capsys.readouterr().err and not (tmp_path / "x.zarr").exists()


def test_collect_vary_records_the_twin_it_babbled_on(tmp_path: Path) -> None:
    out = tmp_path / "varied.zarr"
    assert main(["collect", "--sim", "--lockstep", "--vary", "--seed", "7", "--steps", "20", "--out", str(out)]) == 0
    assert open_run(out).attrs["world"] == drawn(varied(7))
