"""The planner presets: the paper's optimiser at every tick, or with a ready posture between targets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dtxd.config import Config, ConfigError, load
from dtxd.control.controllers import BPTTControl, Ready, dtxnet
from dtxd.control.robot import WorldRobot
from dtxd.control.safety import Safety, SafetyConfig
from dtxd.control.task import ControlTask, LockstepClock, TickRecord
from dtxd.control.timeline import make_pattern
from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.config import ControlConfig, PlannerConfig
from dtxd.perception.task import task_loss

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound


def _run(world, checkpoint: Checkpoint, planner: PlannerConfig, pattern: str, ticks: int) -> list[TickRecord]:
    robot = WorldRobot(world, checkpoint.image_config, checkpoint.calibration, 3200)
    controller = dtxnet(checkpoint, ControlConfig(), planner, SafetyConfig())
    task = ControlTask(robot, controller, Safety(), LockstepClock(), 15.0, 8, pattern=make_pattern(pattern, 15.0, 0))
    records: list[TickRecord] = []
    task.listeners.append(lambda r, obs: records.append(r))
    task.run(ticks=ticks)
    return records


def test_the_presets_build_the_paper_optimiser_or_wrap_it(small_model: Path) -> None:
    ck = Checkpoint(small_model)
    paper = dtxnet(ck, ControlConfig(), PlannerConfig(preset="paper"), SafetyConfig())
    ready = dtxnet(ck, ControlConfig(), PlannerConfig(), SafetyConfig())
    assert isinstance(paper, BPTTControl) and isinstance(ready, Ready) and ready.inner.optimiser.checkpoint is ck
    assert ready.needs_image == paper.needs_image  # a 3+ needs its camera frame either way


TARGET = torch.tensor([0, 0, 0, 1.0, 0, 0, 0, 0])


def _push(optimiser) -> tuple[torch.Tensor, torch.Tensor]:
    """L_control and o of full torque on both motors for the horizon, from one state, under TARGET."""
    h0 = optimiser._h0(np.array([0.2, -0.3, 1.0, -1.0, 0.0, 0.0]), np.zeros((3, 64, 64)))
    with torch.no_grad():
        (loss,), (o,) = optimiser._losses(h0, torch.full((1, 8, 2), 0.3), TARGET)
    return loss, o


def test_quiet_weighs_the_ready_planners_untargeted_steps_and_the_paper_keeps_its_loss(small_model: Path) -> None:
    ck = Checkpoint(small_model)
    paper = dtxnet(ck, ControlConfig(), PlannerConfig(preset="paper", quiet=5.0), SafetyConfig())
    ready = dtxnet(ck, ControlConfig(), PlannerConfig(quiet=5.0), SafetyConfig())
    assert paper.optimiser.quiet == 1.0 and ready.inner.optimiser.quiet == 5.0
    (l5, o), (l1, _) = _push(ready.inner.optimiser), _push(paper.optimiser)
    off = (TARGET == 0).float()
    assert float((off * o**2).mean()) > 1e-6  # the model predicts some sound off the target tick
    assert float(l5 - l1) == pytest.approx(4.0 * float((off * o**2).mean()), rel=1e-4, abs=1e-7)


def test_a_tolerant_objective_counts_a_strike_a_tick_off_as_on_time_and_misses_as_the_paper_does() -> None:
    target = np.array([0, 0, 0, 1.0, 0, 0, 0, 0])
    strikes = np.zeros((5, 8))
    strikes[0, 3] = strikes[1, 2] = strikes[2, 4] = 1.0  # on time, a tick early, a tick late
    strikes[3, 6] = 1.0  # three ticks late; strikes[4]: silence
    paper, tolerant = (
        task_loss(target, strikes, 10, dim=1, quiet=2),
        task_loss(target, strikes, 10, dim=1, quiet=2, tolerance=1),
    )
    np.testing.assert_allclose(tolerant[:3], 0.0)  # the paper charges both the miss and the strike for [1], [2]
    assert paper[1] == paper[2] == pytest.approx((10 + 2) / 8) and paper[0] == 0.0
    np.testing.assert_allclose(tolerant[3:], paper[3:])  # far off or silent: the paper's cost
    torch_loss = task_loss(torch.tensor(target), torch.tensor(strikes), 10, dim=1, quiet=2, tolerance=1)
    np.testing.assert_allclose(torch_loss.numpy(), tolerant)


def test_the_ready_planner_minimises_the_tolerant_objective_and_the_paper_keeps_its_own(small_model: Path) -> None:
    ck = Checkpoint(small_model)
    paper = dtxnet(ck, ControlConfig(), PlannerConfig(preset="paper", tolerance=1), SafetyConfig())
    ready = dtxnet(ck, ControlConfig(), PlannerConfig(tolerance=1), SafetyConfig())
    assert paper.optimiser.tolerance == 0 and ready.inner.optimiser.tolerance == 1
    loss, o = _push(ready.inner.optimiser)
    assert float(loss) == pytest.approx(
        float(task_loss(TARGET, o[None], 10, dim=1, quiet=2.0, tolerance=1)[0]), rel=1e-6
    )


def test_a_tolerance_past_two_ticks_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "dtxd.toml"
    bad.write_text("[planner]\ntolerance = 3\n")
    with pytest.raises(ConfigError, match=r"planner\.tolerance"):
        load(bad)


def test_between_targets_the_ready_posture_holds_the_arm_at_the_middle_of_the_soft_limits(
    world, small_model: Path
) -> None:
    records = _run(world, Checkpoint(small_model), PlannerConfig(), "off", 60)
    pose = (np.array(SafetyConfig().theta_min) + np.array(SafetyConfig().theta_max)) / 2
    assert all(r.loss is not None and np.isnan(r.loss) for r in records[1:])  # the optimiser never ran
    final = np.array(records[-1].angle)
    assert np.abs(final - pose).max() < 0.15, f"arm at {final}, ready pose {pose}"
    assert np.abs(records[-1].velocity).max() < 0.5  # settled, not swinging through


def test_with_a_target_in_the_horizon_the_ready_planner_runs_dtxnet(world, small_model: Path) -> None:
    records = _run(world, Checkpoint(small_model), PlannerConfig(), "constant", 40)
    planned = [r for r in records if r.loss is not None and np.isfinite(r.loss)]
    held = [r for r in records if r.loss is not None and np.isnan(r.loss)]
    assert planned and held
    assert all(max(r.target) > 0 for r in planned) and all(max(r.target) == 0 for r in held)
    assert all(len(r.predicted) == 8 for r in planned)


def test_a_bad_planner_config_is_refused_naming_the_key(tmp_path: Path) -> None:
    for text, named in [
        ('[planner]\npreset = "fast"\n', "preset must be one of paper, ready"),
        ("[planner]\nready_pose = [0.0]\n", "planner.ready_pose needs one angle per servo"),
        ("[planner]\nready_kp = -1.0\n", "ready_kp"),
        ("[planner]\nquiet = -1.0\n", "quiet"),
    ]:
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=named):
            load(path)
    assert Config().planner.preset == "ready"  # the default; README "Planner presets"
