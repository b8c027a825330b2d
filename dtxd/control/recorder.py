"""Records the control task's ticks into a dataset (the format of `dtxd collect`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dtxd.control.robot import Observation
from dtxd.control.task import TickRecord
from dtxd.dataset import DatasetError, DatasetWriter, Step


class Recorder:
    """A tick listener: each tick with a reading and a silhouette becomes one dataset step.

    Writing can fail mid-run (a full disk, a folder gone). Without `on_failure` the error
    propagates from the tick and again from `close` (`dtxd collect` fails with it). With it, the
    recorder stops at the first error, calls `on_failure` with it once (from the control thread:
    the daemon publishes it) and never raises again, so that control goes on; `failure` holds it.
    """

    def __init__(
        self, writer: DatasetWriter, raw_every: int = 0, on_failure: Callable[[str], None] | None = None
    ) -> None:
        self.writer, self.raw_every, self.on_failure = writer, raw_every, on_failure
        self.failure = ""  # why it stopped recording ('' while it records)
        self._t0: float | None = None

    def __call__(self, record: TickRecord, obs: Observation | None) -> None:
        if obs is None or obs.mask is None or self.failure:  # no reading this tick: the gap in time shows it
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
        try:
            self.writer.append(step, obs.image if self.keeps_image(record) else None)
        except (DatasetError, OSError) as exc:
            if self.on_failure is None:
                raise
            self.failure = str(exc)
            self.on_failure(self.failure)

    def keeps_image(self, record: TickRecord) -> bool:
        """Whether this tick's raw RGB frame is stored beside its mask (every `raw_every` ticks)."""
        return bool(self.raw_every) and record.tick % self.raw_every == 0

    def close(self) -> None:
        try:
            self.writer.close()
        except (DatasetError, OSError):
            if not self.failure:  # else it was reported when it happened
                raise
