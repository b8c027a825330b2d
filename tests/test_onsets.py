"""Hit onsets: rises from silence, and strikes on a drum that still rings, on hand-made o and on the twin's sound."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dtxd.config import Config
from dtxd.control.robot import WorldRobot
from dtxd.control.safety import Safety, SafetyConfig
from dtxd.control.task import ControlTask, LockstepClock
from dtxd.dtxnet.step import ControlStep
from dtxd.experiments.metrics import score
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import RISE_MIN, RISE_RATIO, SoundCalibration, onsets
from dtxd.sim.world import World

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

# The shipped calibration (models/sim.toml): o as the eval measures it.
CALIBRATION = SoundCalibration(0.003626474761404097, 0.0731508731842041)


def _rises_from_silence(o: np.ndarray) -> np.ndarray:
    """The onsets before strikes on a ringing drum counted: o rising from 0 only."""
    loud = o > 0
    return np.flatnonzero(loud & ~np.concatenate([[False], loud[:-1]]))


def test_a_clear_rise_on_a_ringing_drum_is_a_new_hit() -> None:
    o = np.array([0, 1.0, 0.33, 0.11, 0.4, 0.13, 0.05, 0])
    assert onsets(o).tolist() == [1, 4]
    assert _rises_from_silence(o).tolist() == [1]


def test_decay_a_small_rise_and_the_window_after_an_onset_are_not_new_hits() -> None:
    assert onsets([0, 1.0, 0.33, 0.11, 0.04]).tolist() == [1]  # a ringing drum's decay
    assert onsets([0, 0.5, 0.2, 0.2 + 0.5 * RISE_MIN]).tolist() == [1]  # below RISE_MIN
    assert onsets([0, 2.0, 0.9, 0.9 * RISE_RATIO * 0.99]).tolist() == [1]  # by more than RISE_MIN, below RISE_RATIO
    # A strike late in its first window reads fully in the next: still one hit.
    assert onsets([0, 0.15, 1.0, 0.33]).tolist() == [1]
    assert onsets([0.15, 1.0, 0.33], before=0.45).tolist() == [1]  # a rise after a tick that was no onset


def test_onsets_of_a_stream_tick_by_tick_are_those_of_the_whole_run() -> None:
    o = [0.2, 0.6, 0.2, 0.5, 0.1, 0, 0.15, 1.0, 0.3, 0.9, 0]
    ticks, before, was = [], 0.0, False
    for k, x in enumerate(o):  # as the control task does it, one tick at a time
        was = onsets([x], before=before, before_onset=was).size > 0
        before = x
        if was:
            ticks.append(k)
    assert ticks == onsets(np.array(o)).tolist() == [0, 3, 6, 9]


class _Script:
    """A controller that sends a fixed torque sequence (then zero), one command a tick."""

    name, needs_image = "script", False

    def __init__(self, torques: list[tuple[float, float]]) -> None:
        self._torques = list(torques)

    def reset(self) -> None:
        """Nothing to forget: the script goes on."""

    def step(self, obs, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        u = np.array(self._torques.pop(0) if self._torques else (0.0, 0.0))
        seq = np.repeat(u[None], len(horizon), axis=0)
        return ControlStep(u, seq, np.zeros(len(horizon)), 0.0, 0.0, seq[None], seq[None])


def _recorded(throw: float, torques: list[tuple[float, float]], ticks: int = 14) -> tuple[np.ndarray, list, list]:
    """A lockstep run on the twin: the arm thrown at the drum at `throw` rad/s, then the script.

    The o per tick as the eval measures it, the control task's own hit flags (what the status
    line and telemetry count) and the world's strikes.
    """
    cfg = Config()
    world = World(seed=0)
    try:
        world.reset(angle=(-0.3, 0.0), velocity=(throw, 0.0))
        robot = WorldRobot(
            world, ImageConfig(), CALIBRATION, cfg.sound.window, render=False, audio_delay=cfg.sound.lockstep_delay
        )
        safety = Safety(dataclasses.replace(SafetyConfig(), brake=False))  # the brake would turn the throw
        task = ControlTask(robot, _Script(torques), safety, LockstepClock(), 15.0, 8)
        records: list = []
        task.listeners.append(lambda record, obs: records.append(record))
        task.run(ticks=ticks)
        return np.array([r.measured for r in records]), [r.hit for r in records], world.impacts
    finally:
        world.close()


def test_two_strikes_close_together_on_the_twin_are_two_hits() -> None:
    # Thrown at the drum, pulled back for one period, then driven in again: a second strike
    # while the first still rings.
    o, flags, strikes = _recorded(4.0, [(0.0, 0.0), (-0.3, 0.0), *[(0.3, 0.0)] * 8])
    loud = [s for s in strikes if s.normal_speed > 0.3]
    assert len(loud) == 2 and loud[1].time - loud[0].time < 0.4, strikes  # two strikes, within 6 periods
    hits = onsets(o)
    assert len(hits) == 2, o
    assert o[hits[1] - 1] > 0  # the second on a drum still loud: the old rule saw one strike
    assert len(_rises_from_silence(o)) == 1
    assert np.flatnonzero(flags).tolist() == hits.tolist()  # the control task counts as the eval does
    assert score(np.zeros(len(o)), o, rate=15.0).n_hits == 2


@pytest.mark.parametrize("throw", [2.0, 4.0, 6.0])
def test_one_strike_decays_as_one_hit_on_the_twin(throw: float) -> None:
    o, flags, strikes = _recorded(throw, [])
    assert sum(s.normal_speed > 0.3 for s in strikes) == 1, strikes
    assert len(onsets(o)) == 1 and sum(flags) == 1, o
    first = onsets(o)[0]
    assert np.all(np.diff(o[first + 1 :]) <= 0), o  # after its fullest window it only decays
