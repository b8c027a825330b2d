"""The control task on the world in lockstep: one tick per period, and nothing a listener does stops it."""

from __future__ import annotations

from dtxd.control.controllers import Babbling, Silent
from dtxd.control.robot import WorldRobot
from dtxd.control.safety import Safety
from dtxd.control.task import ControlTask, LockstepClock
from dtxd.dtxnet.config import BabbleConfig
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration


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


def _band_peaks(delay: float, ticks: int, seed: int = 3) -> list[float]:
    """v per tick of the babbling walk on a fresh world, hearing the drum `delay` s late."""
    from dtxd.sim.world import World

    world = World(seed=seed)
    try:
        robot = WorldRobot(world, ImageConfig(), SoundCalibration(0.05, 0.2), 3200, render=False, audio_delay=delay)
        task = ControlTask(robot, Babbling(BabbleConfig(), seed, 8), Safety(), LockstepClock(), 15.0, 8)
        seen: list[float] = []
        task.listeners.append(lambda record, obs: seen.append(obs.v))
        task.run(ticks=ticks)
        return seen
    finally:
        world.close()


def test_a_lockstep_audio_delay_of_one_period_hears_each_window_one_tick_late() -> None:
    # 3200 samples at 48 kHz are one 15 Hz period, so the delayed window is the tick before's window
    on_time, late = _band_peaks(0.0, 60), _band_peaks(1 / 15, 60)
    assert max(on_time) > 10 * min(on_time)  # the walk struck the drum: there is something to shift
    assert late[0] == on_time[0]  # tick 0: no sound yet on either
    assert late[1:] == on_time[:-1]
