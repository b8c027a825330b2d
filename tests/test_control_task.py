"""The control task on the world in lockstep: one tick per period, and nothing a listener does stops it."""

from __future__ import annotations

from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from dtxd.runtime.controllers import Silent
from dtxd.runtime.loop import ControlTask, LockstepClock
from dtxd.runtime.robot import WorldRobot
from dtxd.runtime.safety import Safety


def test_a_failing_listener_is_counted_and_control_goes_on(world) -> None:
    robot = WorldRobot(world, ImageConfig(), SoundCalibration(0.05, 0.2), 3200)
    task = ControlTask(robot, Silent(2, 8), Safety(), LockstepClock(), 15.0, 8)
    seen = []

    def broken(record, obs) -> None:
        raise RuntimeError("a consumer's bug")

    task.listeners += [broken, lambda record, obs: seen.append(record)]
    task.run(ticks=5)
    assert task.counters.ticks == 5 and task.counters.listener_errors == 5
    assert [r.tick for r in seen] == [0, 1, 2, 3, 4] and all(r.mode == "run" for r in seen)
    assert abs(world.time - 4 / 15) < 1e-5  # four periods stepped (40 substeps of 1/600 s); the fifth is pending
    assert task.counters.overruns == 0  # lockstep never overruns
