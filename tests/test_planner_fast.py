"""The NumPy planner (DTXNetController, engine "numpy") plans as the torch one (engine "torch").

The states are recorded from short lockstep runs of the shipped models on the MuJoCo twin
(the world, the drivers' robot, the task as the eval runs it); each recorded tick is then
planned by both engines from the same previous sequence. A choice may differ only where the
reference's losses tie to float32 rounding, and then the command is the reference's own
sequence of that choice.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from dtxd.config import Config
from dtxd.control.build import build_task, dtxnet_policy, world_robot
from dtxd.control.task import LockstepClock
from dtxd.control.timeline import make_pattern
from dtxd.control.trained import trained_settings
from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.control import ControlConfig, DTXNetController

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = {"3+": ROOT / "models/dtxnet-3+.pt", "default 1-": ROOT / "models/default/dtxnet-1-.pt"}
TICKS = 60  # 4 s at 15 Hz


def _recorded_states(path: Path) -> list[tuple]:
    """(joints, image, target) of each tick of a lockstep run of the checkpoint's own planner."""
    from dtxd.sim.vary import twin
    from dtxd.sim.world import World

    cfg = Config()
    world = World(twin(1, False), seed=1)
    checkpoint = Checkpoint(path)
    trained = trained_settings(cfg, checkpoint)
    robot = world_robot(cfg, world, trained)
    policy = dtxnet_policy(cfg, checkpoint)
    robot.render = policy.controller.needs_image
    task = build_task(cfg, robot, LockstepClock(), policy, pattern=make_pattern("random", trained.rate, 1))
    states: list[tuple] = []

    def record(rec, obs) -> None:
        if obs is not None and rec.angle is not None:
            image = obs.dtxnet_image
            states.append((obs.joints.copy(), None if image is None else image.copy(), np.asarray(rec.target)))

    task.listeners.append(record)
    try:
        task.run(ticks=TICKS)
    finally:
        world.close()
    return states


@pytest.mark.parametrize("name", sorted(SHIPPED))
@pytest.mark.parametrize(("quiet", "tolerance"), [(1.0, 0), (2.0, 0), (2.0, 1)])
def test_numpy_plans_as_torch_on_recorded_states(name: str, quiet: float, tolerance: int) -> None:
    torch.set_num_threads(1)
    ck = Checkpoint(SHIPPED[name])
    states = _recorded_states(SHIPPED[name])
    assert len(states) >= TICKS - 2
    if ck.model.config.uses_image:
        assert sum(s[1] is not None and s[1].any() for s in states) > TICKS // 2  # the twin's camera saw the arm
    ref = DTXNetController(ck, ControlConfig(), quiet, tolerance, engine="torch")
    fast = DTXNetController(ck, ControlConfig(), quiet, tolerance, engine="numpy")
    ties = 0
    for joints, image, target in states:
        if ck.model.config.uses_image and image is None:
            continue
        a = ref.step(joints, image, target)
        b = fast.step(joints, image, target)
        np.testing.assert_allclose(b.candidates, a.candidates, atol=1e-6)
        k_ref = int(np.argmin(np.linalg.norm(a.refined - a.u_seq, axis=(1, 2))))
        k_fast = int(np.argmin(np.linalg.norm(b.refined - b.u_seq, axis=(1, 2))))
        np.testing.assert_allclose(b.refined, a.refined, atol=1e-5)  # same best candidate, same gradient step
        if k_fast != k_ref:  # only a float tie between the reference's own refined losses
            ties += 1
            assert b.loss == pytest.approx(a.loss, rel=1e-5, abs=1e-7)
            np.testing.assert_allclose(b.u_send, a.refined[k_fast, 1], atol=1e-5)
        else:
            np.testing.assert_allclose(b.u_send, a.u_send, atol=1e-5)
            np.testing.assert_allclose(b.o_pred, a.o_pred, atol=1e-5)
            assert b.loss == pytest.approx(a.loss, rel=1e-4, abs=1e-6)
            assert b.gamma == a.gamma
        # Both go on from the reference's plan, so one tie does not make the rest differ.
        fast._np_previous = a.u_seq.astype(np.float32)
    assert ties <= len(states) // 10


def test_the_engine_is_checked() -> None:
    with pytest.raises(ValueError, match="numpy or torch"):
        DTXNetController(Checkpoint(SHIPPED["default 1-"]), engine="onnx")


def test_a_history_model_plans_as_torch(tmp_path: Path) -> None:
    """A K > 1 model (beyond the paper): the history rows go through f_init as in torch."""
    from dtxd.dtxnet import checkpoint
    from dtxd.dtxnet.data import Normalisation
    from dtxd.dtxnet.model import DTXNet, DTXNetConfig
    from dtxd.dtxnet.train import TrainConfig, TrainResult
    from dtxd.perception.image import ImageConfig
    from dtxd.perception.task import SoundCalibration

    for kind in ("1-", "2+"):
        torch.manual_seed(0)
        model = DTXNet(DTXNetConfig(type=kind, history=4)).eval()
        norm = Normalisation(np.full(6, 0.1, np.float32), np.full(6, 2.0, np.float32))
        path = tmp_path / f"h{kind}.pt"
        result = TrainResult(model=model, best_epoch=0, best_val_L_o=0.0)
        train = TrainConfig(history=4)
        checkpoint.save(path, result, train, norm, SoundCalibration(0.004, 0.08), ImageConfig(), [])
        ck = Checkpoint(path)
        ref, fast = DTXNetController(ck, engine="torch"), DTXNetController(ck, engine="numpy")
        rng = np.random.default_rng(3)
        for k in range(10):
            history = rng.normal(size=(4, 9)).astype(np.float32)
            image = rng.random((3, 64, 64), dtype=np.float32) if kind[0] == "2" else None
            target = np.zeros(8)
            target[k % 8] = 1.0
            a, b = ref.step(None, image, target, history), fast.step(None, image, target, history)
            np.testing.assert_allclose(b.u_send, a.u_send, atol=1e-5)
            np.testing.assert_allclose(b.o_pred, a.o_pred, atol=1e-5)
        assert dataclasses.is_dataclass(b)
