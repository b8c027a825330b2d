"""The oracle of `dtxd eval`: sampling-based MPC with the true MuJoCo world as the model.

It aims at the same targets over the same horizon as DTXNET (T_control steps, L_control with
the same alpha), but it predicts o by simulating copies of the twin's world state: the arm,
the drum's sound, the band peak and the calibration, exactly what produces the measured o.
It shows how close to the best a learned model gets. Where no target is in sight every quiet
sequence costs the same, so a tiny extra cost pulls the arm back to its start pose, where a
swing at the drum fits in the horizon (otherwise it drifts to the soft limits and misses).
It runs in lockstep with the world (the world waits while it plans), so its planning time
never delays the arm.

Each tick keeps the daemon's timing: u(0) is the command already being applied, and the plan
chooses u(1..T_control-1), of which u(1) is sent at the next tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtxd.config import Config
from dtxd.control.robot import Observation, WorldRobot
from dtxd.control.safety import Safety, SafetyConfig
from dtxd.dtxnet.config import ControlConfig
from dtxd.dtxnet.step import ControlStep
from dtxd.perception.sound import band_peak
from dtxd.perception.task import SoundCalibration, task_loss
from dtxd.sim.world import World


@dataclass(frozen=True)
class OracleConfig:
    """How hard the oracle searches each tick."""

    # rollouts of the true world per tick, in two rounds; 48 scored alike (Constant 0.0085 vs
    # 0.0092, Random 0.248 vs 0.283, seed 0) at 1.5 times the cost
    samples: int = 32
    sigma: float = 0.1  # N m, spread of the first round's perturbations (halved in the second)
    ready: float = 1e-3  # weight per rad^2 of the final angles' distance from the start pose
    seed: int = 0  # of the perturbations

    def __post_init__(self) -> None:
        if self.samples < 1 or self.sigma <= 0:
            raise ValueError(f"oracle needs samples >= 1 and sigma > 0, got {self}")

    def check(self, control: ControlConfig) -> None:
        """Raise ValueError unless both rounds have room beside the N1 fixed candidates."""
        least = 2 * control.N1 + 2
        if self.samples < least:
            raise ValueError(f"oracle samples must be >= {least} with N1 = {control.N1}, got {self.samples}")


class Oracle:
    """Plans command sequences by rolling out copies of a `World`."""

    def __init__(
        self,
        world: World,
        control: ControlConfig,
        safety: SafetyConfig,
        calibration: SoundCalibration,
        window: int,
        config: OracleConfig,
        delay: int = 0,
    ) -> None:
        config.check(control)
        self.control, self.calibration, self.window, self.config = control, calibration, window, config
        self._kept = window + delay  # samples: the heard window and, after it, the ones not heard yet
        # The rollouts pass each command through the same safety layer as the real ones.
        self._safety = Safety(safety)
        self._sim, self._base = World(world.params), World(world.params)
        self._rng = np.random.default_rng(config.seed)
        c = control
        self._levels = np.linspace(c.u_min, c.u_max, c.N1 - 1)
        self._previous = np.zeros((c.T_control, 2))
        self._angle_now = np.zeros(2)  # the world's angles at the tick being planned

    def _first_step(self, world: World, audio: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, float]:
        """Step the base copy of `world` through u(0), the command already applied; the heard window and o(1).

        Every candidate starts with u(0), so its step is simulated once a round, not per candidate.
        """
        base = self._base
        base.copy_from(world)
        self._angle_now = world.joint_state().angle  # what the brake of the first rollout step compares with
        base.step(u0)
        heard = np.concatenate([audio[-self._kept :], base.pull_audio()])[-self._kept :]
        return heard, self._task_state(heard)

    def _task_state(self, heard: np.ndarray) -> float:
        """o of the window heard, which ends the delay before the newest samples (`WorldRobot`)."""
        return self.calibration.task_state(band_peak(heard[: self.window], self._base.params.sound.sample_rate))

    def predict(self, heard: np.ndarray, o_first: float, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """o(1..T) of the sequence u (T, motors), and the final angles, from the base copy after u(0).

        `heard` and `o_first` are what `_first_step` returned.
        """
        sim = self._sim
        sim.copy_from(self._base)
        o = np.zeros(len(u))
        o[0] = o_first
        before = self._angle_now
        for i in range(1, len(u)):
            js = sim.joint_state()
            sim.step(self._safety.filter(u[i], js.angle, js.velocity, before))
            before = js.angle
            heard = np.concatenate([heard, sim.pull_audio()])[-self._kept :]
            o[i] = self._task_state(heard)
        return o, sim.joint_state().angle

    def _candidates(self, u0: np.ndarray, n: int, centre: np.ndarray, sigma: float) -> np.ndarray:
        """n sequences starting with u0: `centre` perturbed by Gaussian noise of `sigma`, clipped."""
        c = self.control
        u = centre[None] + sigma * self._rng.standard_normal((n, *centre.shape))
        u = np.clip(u, c.u_min, c.u_max)
        u[:, 0] = u0
        return u

    def _switches(self, u0: np.ndarray, n: int) -> np.ndarray:
        """n bang-bang-like sequences: a random command a, then from a random step on a random b."""
        c = self.control
        a, b = (self._rng.uniform(c.u_min, c.u_max, (n, 1, 2)) for _ in range(2))
        switch = self._rng.integers(1, c.T_control, (n, 1, 1))
        u = np.where(np.arange(c.T_control)[None, :, None] < switch, a, b)
        u[:, 0] = u0
        return u

    @staticmethod
    def _retimed(u: np.ndarray) -> np.ndarray:
        """u one step later and one step earlier (u(0) kept): the same swing, landing at another tick."""
        later = np.concatenate([u[:2], u[1:-1]])
        earlier = np.concatenate([u[:1], u[2:], u[-1:]])
        return np.stack([later, earlier])

    def step(self, world: World, audio: np.ndarray, u0: np.ndarray, target: np.ndarray) -> ControlStep:
        """One tick: the world now, the audio heard so far, the command being applied, o_target(1..T)."""
        c, cfg = self.control, self.config
        shifted = np.concatenate([[u0], self._previous[2:], self._previous[-1:]])
        constants = np.repeat(self._levels[:, None, None], c.T_control, axis=1) * np.ones((1, 1, 2))
        constants[:, 0] = u0
        first = cfg.samples // 2 - len(constants) - 1
        batch = np.concatenate(
            [
                shifted[None],
                constants,
                self._candidates(u0, first // 3, shifted, cfg.sigma),
                self._switches(u0, first - first // 3),
            ]
        )
        after_u0 = self._first_step(world, audio, u0)
        best_u, best_o, best_loss = self._best(after_u0, batch, target)
        retimed = self._retimed(best_u)
        second = np.concatenate(
            [retimed, self._candidates(u0, cfg.samples - len(batch) - len(retimed), best_u, cfg.sigma / 2)]
        )
        u, o, loss = self._best(after_u0, second, target)
        if loss < best_loss:
            best_u, best_o, best_loss = u, o, loss
        self._previous = best_u
        return ControlStep(best_u[1].copy(), best_u.copy(), best_o, best_loss, 0.0, batch, second)

    def _best(self, after_u0: tuple[np.ndarray, float], batch: np.ndarray, target: np.ndarray):
        """The sequence of `batch` with the lowest cost (L_control + the ready term), its o and cost."""
        losses, outs = [], []
        for u in batch:
            o, angle = self.predict(*after_u0, u)
            outs.append(o)
            losses.append(task_loss(target, o, self.control.alpha) + self.config.ready * float(angle @ angle))
        k = int(np.argmin(losses))
        return batch[k], outs[k], losses[k]


class OraclePolicy:
    """The oracle as the control task's controller: it plans on the lockstep robot's own world."""

    name = "oracle"
    needs_image = False

    def __init__(self, robot: WorldRobot, cfg: Config, calibration: SoundCalibration, oracle: OracleConfig) -> None:
        self.robot = robot
        safety, window = SafetyConfig.of(cfg), cfg.sound.window
        self.planner = Oracle(robot.world, cfg.control, safety, calibration, window, oracle, robot.delay)

    def reset(self) -> None:
        """The plan carries over: the oracle always knows the world."""

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        return self.planner.step(self.robot.world, self.robot.audio, applied, horizon)
