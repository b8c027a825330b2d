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


def test_quiet_weighs_the_ready_planners_untargeted_steps_and_the_paper_keeps_its_loss(small_model: Path) -> None:
    ck = Checkpoint(small_model)
    paper = dtxnet(ck, ControlConfig(), PlannerConfig(preset="paper", quiet=5.0), SafetyConfig())
    ready = dtxnet(ck, ControlConfig(), PlannerConfig(quiet=5.0), SafetyConfig())
    assert paper.optimiser.quiet == 1.0 and ready.inner.optimiser.quiet == 5.0
    h0 = ready.inner.optimiser._h0(np.array([0.2, -0.3, 1.0, -1.0, 0.0, 0.0]), np.zeros((3, 64, 64)))
    u, target = torch.full((1, 8, 2), 0.3), torch.tensor([0, 0, 0, 1.0, 0, 0, 0, 0])
    with torch.no_grad():
        (l5,), (o,) = ready.inner.optimiser._losses(h0, u, target)
        (l1,), _ = paper.optimiser._losses(h0, u, target)
    off = (target == 0).float()
    assert float((off * o**2).mean()) > 1e-6  # the model predicts some sound off the target tick
    assert float(l5 - l1) == pytest.approx(4.0 * float((off * o**2).mean()), rel=1e-4, abs=1e-7)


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
