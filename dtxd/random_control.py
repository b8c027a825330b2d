"""Type 0 of the paper's experiments: the random torque of data collection, no optimisation."""

from __future__ import annotations

import numpy as np

from dtxd.babble import BabbleConfig, RandomTorque
from dtxd.dtxnet.control import ControlStep


class RandomController:
    """Speaks the controller's interface, but sends the babbling random walk (Type 0)."""

    def __init__(self, config: BabbleConfig, seed: int, horizon: int) -> None:
        self._config, self._seed, self._horizon = config, seed, horizon
        self.reset()

    def reset(self) -> None:
        """Nothing to forget: the walk goes on (as it would in collection)."""
        if not hasattr(self, "_walk"):
            self._walk = RandomTorque(self._config, np.random.default_rng(self._seed))

    def step(self, joints: np.ndarray, image: np.ndarray | None, target: np.ndarray) -> ControlStep:
        u = self._walk(np.asarray(joints)[:2])
        seq = np.repeat(u[None], self._horizon, axis=0)
        zeros = np.zeros(self._horizon)
        return ControlStep(u, seq, zeros, float("nan"), 0.0, seq[None], seq[None])
