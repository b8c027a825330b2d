"""The controllers the control task runs: DTXNET, the babbling random walk (Type 0), the silent arm."""

from __future__ import annotations

import numpy as np

from dtxd.babble import BabbleConfig, RandomTorque
from dtxd.dtxnet.control import ControlStep, DTXNetController
from dtxd.runtime.robot import Observation


def _hold(u: np.ndarray, horizon: int) -> ControlStep:
    """A plan that holds u for the whole horizon and predicts nothing."""
    seq = np.repeat(np.asarray(u, dtype=float)[None], horizon, axis=0)
    return ControlStep(seq[0].copy(), seq, np.zeros(horizon), float("nan"), 0.0, seq[None], seq[None])


class DTXNet:
    """The paper's real-time optimisation (Sec. II-D) on the observation's joints and image."""

    def __init__(self, optimiser: DTXNetController) -> None:
        self.optimiser = optimiser
        self.name = f"DTXNET {optimiser.model.config.type}"
        self.needs_image = optimiser.model.config.uses_image

    def reset(self) -> None:
        self.optimiser.reset()

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        return self.optimiser.step(obs.joints, obs.dtxnet_image, horizon)


class Babbling:
    """The random torque of data collection (paper Sec. II-C); Type 0 of the experiments."""

    needs_image = False

    def __init__(self, config: BabbleConfig, seed: int, horizon: int, name: str = "type0") -> None:
        self.name, self._horizon = name, horizon
        self._walk = RandomTorque(config, np.random.default_rng(seed))

    def reset(self) -> None:
        """Nothing to forget: the walk goes on, as it does in collection."""

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        return _hold(self._walk(obs.angle), self._horizon)


class Silent:
    """Zero torque: the arm that never strikes, the baseline every controller must beat."""

    name = "silent"
    needs_image = False

    def __init__(self, motors: int, horizon: int) -> None:
        self._zero, self._horizon = np.zeros(motors), horizon

    def reset(self) -> None:
        """Nothing to forget."""

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        return _hold(self._zero, self._horizon)
