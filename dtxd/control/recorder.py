"""Records the control task's ticks into a dataset (the format of `dtxd collect`)."""

from __future__ import annotations

import numpy as np

from dtxd.control.robot import Observation
from dtxd.control.task import TickRecord
from dtxd.dataset import DatasetWriter, Step


class Recorder:
    """A tick listener: each tick with a reading and a silhouette becomes one dataset step."""

    def __init__(self, writer: DatasetWriter, raw_every: int = 0) -> None:
        self.writer, self.raw_every = writer, raw_every
        self._t0: float | None = None

    def __call__(self, record: TickRecord, obs: Observation | None) -> None:
        if obs is None or obs.mask is None:  # no reading this tick: the gap in time shows the lost step
            return
        if self._t0 is None:
            self._t0 = obs.t
        step = Step(
            obs.t - self._t0,
            obs.angle,
            obs.velocity,
            obs.torque,
            np.asarray(record.command),
            obs.mask,
            obs.flow,
            record.measured,
            record.band_peak,
        )
        self.writer.append(step, obs.image if self.keeps_image(record) else None)

    def keeps_image(self, record: TickRecord) -> bool:
        """Whether this tick's raw RGB frame is stored beside its mask (every `raw_every` ticks)."""
        return bool(self.raw_every) and record.tick % self.raw_every == 0

    def close(self) -> None:
        self.writer.close()
