"""The controllers the control task runs: DTXNET, the babbling random walk (Type 0), the silent arm."""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from dtxd.control.babble import RandomTorque
from dtxd.control.robot import Observation
from dtxd.control.safety import SafetyConfig
from dtxd.dtxnet.config import BabbleConfig, ControlConfig, PlannerConfig
from dtxd.dtxnet.step import ControlStep

if TYPE_CHECKING:  # torch: the DTXNET controllers import it when they are made (`dtxnet`)
    from dtxd.dtxnet.checkpoint import Checkpoint
    from dtxd.dtxnet.control import DTXNetController


def _hold(u: np.ndarray, horizon: int) -> ControlStep:
    """A plan that holds u for the whole horizon and predicts nothing."""
    seq = np.repeat(np.asarray(u, dtype=float)[None], horizon, axis=0)
    return ControlStep(seq[0].copy(), seq, np.zeros(horizon), float("nan"), 0.0, seq[None], seq[None])


class TickHistory:
    """The last K ticks as a history-K DTXNET's f_init reads them: [s(tau); o(tau); u(tau-1)] each.

    The rows are built exactly as dtxd.dtxnet.data builds a window's. Until K ticks have been
    seen (a run's start, after a pause or a skipped tick) the oldest row is repeated and the
    command before the first is zero: an arm at rest, as every run starts.
    """

    def __init__(self, ticks: int, motors: int, period: float | None) -> None:
        self.ticks, self._motors = ticks, motors
        self._gap = 1.5 * period if period else math.inf  # a longer wait between ticks skipped one
        self.clear()

    def clear(self) -> None:
        """Forget every tick."""
        self._rows: deque[np.ndarray] = deque(maxlen=self.ticks)
        self._u_before, self._t = np.zeros(self._motors), -math.inf

    def push(self, obs: Observation, applied: np.ndarray) -> np.ndarray:
        """Add tick t with the command `applied` from it on; the (K, tick_dim) rows of t-K+1..t."""
        if obs.t - self._t > self._gap:
            self.clear()
        self._rows.append(np.concatenate([obs.joints, [obs.o], self._u_before]))
        self._u_before, self._t = np.asarray(applied, dtype=float).copy(), obs.t
        pad = [self._rows[0]] * (self.ticks - len(self._rows))
        return np.stack([*pad, *self._rows])


class BPTTControl:
    """Control by backpropagation through time (paper Sec. II-D, Eq. 5): DTXNET optimises u over T_control."""

    def __init__(self, optimiser: DTXNetController) -> None:
        self.optimiser = optimiser
        m = optimiser.model.config
        self.name = f"DTXNET {m.type}" + (f" history {m.history}" if m.history > 1 else "")
        self.needs_image = m.uses_image
        rate = optimiser.checkpoint.control_rate
        self.history = TickHistory(m.history, m.command_dim, 1.0 / rate if rate else None) if m.history > 1 else None

    def reset(self) -> None:
        """Forget the plan and the ticks seen: control pauses, and the ticks of the pause are not seen."""
        self.optimiser.reset()
        if self.history is not None:
            self.history.clear()

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        return self.optimiser.step(obs.joints, obs.dtxnet_image, horizon, self.observe(obs, applied))

    def hold(self, obs: Observation, applied: np.ndarray) -> None:
        """A tick another command drives (the ready hold): forget the plan, keep the tick in the history."""
        self.optimiser.reset()
        self.observe(obs, applied)

    def observe(self, obs: Observation, applied: np.ndarray) -> np.ndarray | None:
        """The history rows up to this tick, None for the paper's model (history 1)."""
        return None if self.history is None else self.history.push(obs, applied)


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


class Ready:
    """DTXNET while a target is in the horizon, a PD hold at the ready pose otherwise (PlannerConfig `ready`)."""

    def __init__(self, inner: BPTTControl, config: PlannerConfig, safety: SafetyConfig) -> None:
        self.inner = inner
        self.name = f"{inner.name} + ready posture"
        self.needs_image = inner.needs_image
        lo, hi = np.asarray(safety.theta_min, float), np.asarray(safety.theta_max, float)
        self._pose = np.asarray(config.ready_pose, float) if config.ready_pose else (lo + hi) / 2
        self._gains = config.ready_kp, config.ready_kd
        c = inner.optimiser.config
        self._u_limit = c.u_min, c.u_max

    def reset(self) -> None:
        self.inner.reset()

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        if np.any(np.asarray(horizon) > 0):
            return self.inner.step(obs, horizon, applied)
        self.inner.hold(obs, applied)  # the next plan starts afresh, not from a sequence the hold has overridden
        kp, kd = self._gains
        u = np.clip(kp * (self._pose - obs.angle) - kd * obs.velocity, *self._u_limit)
        return _hold(u, len(horizon))


class Explore:
    """Another controller's command plus Gaussian noise: control-run data that also covers the states around its own."""

    def __init__(self, inner, sigma: float, seed: int, u_limit: tuple[float, float]) -> None:
        if not sigma >= 0:
            raise ValueError(f"exploration noise must be >= 0 N m, got {sigma}")
        self.inner, self.sigma, self._limit = inner, sigma, u_limit
        self.name = f"{inner.name} + noise {sigma:g} N m"
        self.needs_image = inner.needs_image
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self.inner.reset()

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        plan = self.inner.step(obs, horizon, applied)
        u = plan.u_send + self.sigma * self._rng.standard_normal(plan.u_send.shape)
        return dataclasses.replace(plan, u_send=np.clip(u, *self._limit))


def dtxnet(
    checkpoint: Checkpoint, control: ControlConfig, planner: PlannerConfig, safety: SafetyConfig
) -> BPTTControl | Ready:
    """The DTXNET controller of a checkpoint under the planner's preset."""
    from dtxd.dtxnet.control import DTXNetController  # torch: imported by the controllers that need it

    if planner.preset == "paper":
        return BPTTControl(DTXNetController(checkpoint, control))
    optimiser = DTXNetController(checkpoint, control, planner.quiet, planner.tolerance)
    return Ready(BPTTControl(optimiser), planner, safety)
