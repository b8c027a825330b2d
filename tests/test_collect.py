"""`dtxd collect --sim`: babbling through the real drivers and twins, killed with SIGKILL mid-run.

One collection serves the whole session (`killed_run` in conftest.py): it runs as `dtxd
collect` in a subprocess and is killed with SIGKILL once it has flushed 600 steps; the dataset
it leaves must open, follow the paper's torque rule step by step, and train (test_dtxnet_train).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtxd.cli import main
from dtxd.control.controllers import Babbling
from dtxd.control.safety import SafetyConfig
from dtxd.dataset import open_run, raw_frames
from dtxd.dtxnet.config import BabbleConfig

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def test_a_killed_collection_leaves_a_readable_run(killed_run) -> None:
    path, flushed = killed_run
    run = open_run(path)
    assert flushed <= run.n_steps <= flushed + 2 * 15 + 15  # at most the last second or so is lost
    assert run.attrs["sim"] is True and run.attrs["versions"]["torch"]
    assert run.attrs["config"]["babble"]["du_max"] == 0.1
    frames, index = raw_frames(path)
    assert len(frames) == len(index) >= run.n_steps // 75 and frames.shape[1:] == (480, 640, 3)


def test_steps_are_15_hz_and_the_sensors_are_live(killed_run) -> None:
    run = open_run(killed_run[0])
    dt = np.diff(run.arrays["time"])
    assert np.median(dt) == pytest.approx(1 / 15, abs=0.002)
    assert (run.arrays["image"].sum(axis=(1, 2)) > 20).mean() > 0.95  # the arm is seen
    assert np.abs(run.arrays["flow"]).max() > 0.1  # and seen moving
    assert np.ptp(run.arrays["angle"][:, 0]) > 0.5  # the shoulder swings
    assert run.arrays["v"].max() > 0.02  # the drum was hit


def test_the_recorded_commands_follow_the_papers_random_torque_through_the_safety_layer(killed_run) -> None:
    run = open_run(killed_run[0])
    cfg, safety = BabbleConfig(), SafetyConfig()
    u, q = run.arrays["command"], run.arrays["angle"]
    du = np.diff(u, axis=0)
    assert np.abs(u).max() <= cfg.u_max + 1e-6
    # The walk moves by at most du_max a step (collection babbles without the velocity brake),
    # except where the safety layer pushed back past a soft limit.
    assert (np.abs(du) <= cfg.du_max + 1e-6).all(axis=1).mean() > 0.8  # 0.88 in a 60 s run, 0.87 in 40 s
    # Past a soft limit, the command sent points back inside, at least push_back strong.
    above, below = q > np.array(cfg.theta_max), q < np.array(cfg.theta_min)
    assert above.any() and (u[above] <= -safety.push_back + 1e-6).all()
    assert below.any() and (u[below] >= safety.push_back - 1e-6).all()


def test_the_babbling_walk_turns_back_past_the_soft_limits() -> None:
    cfg = BabbleConfig()
    walk = Babbling(cfg, seed=0, horizon=8)
    inside = np.zeros(2)
    first = walk.step(_obs(inside), np.zeros(8), np.zeros(2)).u_send
    assert np.abs(first).max() <= cfg.du_max
    past = np.array([cfg.theta_max[0] + 0.1, cfg.theta_min[1] - 0.1])
    second = walk.step(_obs(past), np.zeros(8), np.zeros(2)).u_send
    np.testing.assert_allclose(second - first, [-cfg.du_max, cfg.du_max])


def _obs(angle: np.ndarray):
    from dtxd.control.robot import Observation

    z = np.zeros(2)
    return Observation(0.0, angle, z, z, 0.0, None, None, float("-inf"), None, 0.0, 0.0, 0.0, 0)


def test_measured_torque_follows_the_command(killed_run) -> None:
    run = open_run(killed_run[0])
    u, tau = run.arrays["command"][:-1], run.arrays["torque"][1:]  # applied during the next period
    assert np.corrcoef(u[:, 0], tau[:, 0])[0, 1] > 0.9


def test_a_wrong_serial_port_is_named(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text('[xm430]\nport = "/dev/ttyUSB-missing"\n')
    assert main(["--config", str(cfg), "collect", "--steps", "10", "--out", str(tmp_path / "x.zarr")]) == 69
    assert "/dev/ttyUSB-missing" in capsys.readouterr().err
    assert not (tmp_path / "x.zarr").exists()


@pytest.mark.slow
def test_a_controller_run_records_the_default_model_striking_constant_targets(tmp_path: Path) -> None:
    out, model = tmp_path / "control.zarr", "models/default/dtxnet-1-.pt"
    args = ["collect", "--sim", "--lockstep", "--steps", "75", "--seed", "100", "--controller", model]
    assert main([*args, "--targets", "constant", "--out", str(out)]) == 0
    run = open_run(out)
    assert run.n_steps == 75 and run.attrs["controller"]["targets"] == "constant"
    assert run.attrs["controller"]["name"] == "DTXNET 1- + ready posture"
    o = run.arrays["o"]
    assert 2 <= np.sum((o[1:] > 0) & (o[:-1] == 0)) <= 4  # 5 s of a hit every 2 s, struck
    assert np.abs(run.arrays["command"]).max() <= SafetyConfig().torque_limit + 1e-6
    noisy = tmp_path / "noisy.zarr"
    assert main([*args, "--targets", "constant", "--noise", "0.05", "--out", str(noisy)]) == 0
    assert open_run(noisy).attrs["controller"]["name"].endswith("+ noise 0.05 N m")
    assert not np.array_equal(open_run(noisy).arrays["command"], run.arrays["command"])


@pytest.mark.slow
def test_an_oracle_run_records_the_oracle_striking_on_the_lockstep_world(tmp_path: Path, capsys) -> None:
    out = tmp_path / "oracle.zarr"
    args = ["--config", "models/sim.toml", "collect", "--sim", "--steps", "45", "--seed", "400"]
    args += ["--controller", "oracle"]
    assert main([*args, "--targets", "constant", "--out", str(out)]) == 78  # it plans on the world: lockstep only
    assert "needs --sim --lockstep" in capsys.readouterr().err and not out.exists()
    assert main([*args, "--lockstep", "--targets", "constant", "--out", str(out)]) == 0
    run = open_run(out)
    assert run.attrs["controller"] == {"model": "oracle", "targets": "constant", "noise": 0.0, "name": "oracle"}
    o = run.arrays["o"]
    assert np.sum((o[1:] > 0) & (o[:-1] == 0)) == 1  # the one target of the 3 s, at 2 s
    assert abs(int(np.argmax(o)) - 30) <= 2


def test_exploration_noise_without_a_controller_is_refused(tmp_path: Path, capsys) -> None:
    args = ["collect", "--sim", "--lockstep", "--steps", "5", "--noise", "0.1", "--out", str(tmp_path / "x.zarr")]
    assert main(args) == 78  # EX_CONFIG
    assert "give --controller MODEL" in capsys.readouterr().err
    assert not (tmp_path / "x.zarr").exists()


def test_babbling_and_the_oracle_load_without_torch() -> None:
    # torch is seconds of import (more on a small robot computer); only a DTXNET model needs it
    code = "import sys, dtxd.offline.collect, dtxd.experiments.oracle; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False", done.stdout
