"""`dtxd collect`: the paper's random-torque babbling (Sec. II-C), recorded as a dataset.

The control task runs the babbling controller at 15 Hz and the recorder stores every tick. On
the robot the drivers talk to the hardware; with `--sim` they talk to the twins of a `TwinRig`
that runs the world in real time; with `--sim --lockstep` the task drives the MuJoCo world
directly, one period per tick, as fast as the machine allows (the same perception code, the
same dataset format).

SIGTERM and SIGINT stop it cleanly, as they stop the daemon: the loop ends after the current
tick, the dataset is flushed and closed with its counters, torque goes off and the drivers and
twins close (the microphone twin's temporary directory with them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtxd.config import Config
from dtxd.control.build import Policy, baseline_policy, build_task, driver_robot, dtxnet_policy, safety_for, world_robot
from dtxd.control.controllers import Babbling, Explore
from dtxd.control.devices import Supervisor, open_devices, wait_for_sensors
from dtxd.control.recorder import Recorder
from dtxd.control.robot import Observation, Robot, WorldRobot
from dtxd.control.task import Controller, ControlTask, LockstepClock, TickRecord, WallClock
from dtxd.control.timeline import Pattern, make_pattern
from dtxd.control.trained import trained_settings
from dtxd.dataset import DatasetWriter
from dtxd.offline.frames import BLOCK, DeferredCamera
from dtxd.versions import versions

log = logging.getLogger(__name__)


ORACLE = "oracle"  # `--controller oracle`: the eval's oracle, planning on the lockstep world itself


@dataclass(frozen=True)
class ControlRun:
    """What `dtxd collect --controller` records instead of babbling: a DTXNET checkpoint's or the oracle's control.

    Data along the states a controller visits, for retraining its model (README "Planner presets").
    """

    # The checkpoint (it runs under the config's [planner] with its own trained settings), or
    # ORACLE (lockstep only, with the config's calibration)
    model: Path | str
    targets: str = "random"  # the target generation: constant or random (seeded by [collect] seed)
    noise: float = 0.0  # N m, std of Gaussian noise added to each command (exploration)

    @property
    def oracle(self) -> bool:
        return str(self.model) == ORACLE

    def as_dict(self) -> dict:
        return {"model": str(self.model), "targets": self.targets, "noise": self.noise}


def collect(
    cfg: Config,
    out: Path,
    sim: bool,
    steps: int | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    lockstep: bool = False,
    rerun: Path | None = None,
    control: ControlRun | None = None,
    vary: bool = False,
) -> Path:
    """Record `steps` of random torque (or of `control`) into a new dataset at `out`; returns its path.

    With `rerun`, the run is also written there as an .rrd recording (the panels of `dtxd view`).
    With `vary` the lockstep world is the seed's varied twin (`sim.vary`).
    """
    steps = steps or cfg.collect.steps
    if lockstep and not sim:
        raise ValueError("--lockstep runs the twin's world directly: it needs --sim")
    if vary and not lockstep:
        raise ValueError("--vary varies the lockstep twin: it needs --sim --lockstep")
    if control is not None and control.oracle:
        if not lockstep:
            raise ValueError("--controller oracle plans on the twin's world itself: it needs --sim --lockstep")
        if cfg.sound.calibration() is None:
            raise ValueError("--controller oracle scores its rollouts with [sound] v_thre, v_ref: run dtxd calibrate")
    plan = _plan(cfg, control)
    cfg, c = plan.cfg, plan.cfg.collect
    with StopSignals() as stop, _rig(cfg, sim, lockstep, vary) as rig:
        robot, policy = rig.robot, plan.policy(rig.robot)
        controller = policy.controller
        attrs = {
            "seed": c.seed,
            "sim": sim,
            "lockstep": lockstep,
            "world": rig.world,
            "control_rate": c.rate,
            "config": json_safe(dataclasses.asdict(cfg)),
            "calibration": cfg.sound.calibration().as_dict() if cfg.sound.calibration() else None,
            "raw_every": c.raw_every,
            "controller": control.as_dict() | {"name": controller.name} if control else {"name": controller.name},
            "versions": versions(),
        }
        writer = DatasetWriter(out, attrs, rig.background)
        recorder = _camera(robot, _recorder(Recorder(writer, c.raw_every), rerun, out, cfg, lockstep), cfg, steps)
        safety = safety_for(cfg, policy.trained, brake=plan.brake)
        task = build_task(cfg, robot, rig.clock, policy, safety=safety, pattern=plan.pattern, listeners=[recorder])
        if progress is not None:
            task.listeners.append(_progress(task, steps, progress))
        try:
            task.run(ticks=steps, stop=stop.event)
        finally:
            if stop.received:
                log.warning(
                    "%s received: collection stopped after %d of %d steps", stop.received, task.counters.ticks, steps
                )
            counts = {"overruns": task.counters.overruns, "hits": task.counters.hits, "bus_restarts": rig.restarts()}
            counts["watchdog_expiries"] = getattr(robot, "watchdog_expiries", 0)
            try:
                for key, value in counts.items():
                    writer.set_attr(key, value)
            finally:
                recorder.close()
            log.info("dataset %s closed with %d steps", out, writer.n_steps)
    return out


@dataclass(frozen=True)
class Plan:
    """What a collection runs: the config it records with, its policy (made from the robot), safety and targets."""

    cfg: Config
    policy: Callable[[object], Policy]
    brake: bool  # the safety layer's velocity brake
    pattern: Pattern


def _plan(cfg: Config, control: ControlRun | None) -> Plan:
    """Babbling, or a control run: a checkpoint's DTXNET (with its trained settings) or the oracle."""
    c = cfg.collect
    if control is None:
        babbling = baseline_policy(cfg, Babbling(cfg.babble, c.seed, cfg.control.T_control, name="babbling"))
        # The paper's babbling turns back past the soft limits itself; the velocity brake would
        # replace most of its commands, so collection goes without it.
        return Plan(cfg, lambda robot: babbling, False, Pattern())
    if control.oracle:

        def oracle(robot: WorldRobot) -> Policy:
            return baseline_policy(cfg, _explored(_oracle(cfg, robot), control, cfg))

        return Plan(cfg, oracle, True, make_pattern(control.targets, c.rate, c.seed))
    from dtxd.dtxnet.checkpoint import Checkpoint  # torch: babbling and the oracle run without it

    checkpoint = Checkpoint(control.model)
    policy = dtxnet_policy(cfg, checkpoint)  # o and the images as the model was trained with them
    trained = policy.trained
    cfg = dataclasses.replace(
        cfg,
        image=trained.image,
        sound=dataclasses.replace(cfg.sound, v_thre=trained.calibration.v_thre, v_ref=trained.calibration.v_ref),
        collect=dataclasses.replace(c, rate=trained.rate),
    )
    policy = dataclasses.replace(policy, controller=_explored(policy.controller, control, cfg))
    return Plan(cfg, lambda robot: policy, True, make_pattern(control.targets, trained.rate, c.seed))


def _explored(controller: Controller, control: ControlRun, cfg: Config) -> Controller:
    """The controller, with the run's exploration noise on each command if it has any."""
    if not control.noise:
        return controller
    return Explore(controller, control.noise, cfg.collect.seed, (cfg.control.u_min, cfg.control.u_max))


def _oracle(cfg: Config, robot: WorldRobot) -> Controller:
    """The eval's oracle (`dtxd.experiments.oracle`) on the lockstep robot's world, with the config's calibration."""
    from dtxd.experiments.oracle import OracleConfig, OraclePolicy

    return OraclePolicy(robot, cfg, cfg.sound.calibration(), OracleConfig(seed=cfg.collect.seed))


@dataclass(frozen=True)
class Rig:
    """Where a collection runs: the robot, the empty-scene picture, the clock, and the drivers' restart count."""

    robot: Robot
    background: np.ndarray
    clock: WallClock | LockstepClock
    restarts: Callable[[], int]
    world: dict[str, float] | None = None  # the varied twin's drawn parameters; None: nominal or hardware


@contextlib.contextmanager
def _rig(cfg: Config, sim: bool, lockstep: bool, vary: bool = False) -> Iterator[Rig]:
    """The drivers in real time (hardware or twins, supervised) or the world in lockstep (varied with `vary`)."""
    trained = trained_settings(cfg, None)
    if lockstep:
        from dtxd.sim.vary import drawn, twin
        from dtxd.sim.world import World

        world = World(twin(cfg.collect.seed, vary), seed=cfg.collect.seed)
        try:
            # With camera workers, _camera renders the frames beside the loop instead of in it.
            robot = world_robot(cfg, world, trained, render=cfg.collect.camera_workers == 0)
            yield Rig(robot, robot.background, LockstepClock(), lambda: 0, drawn(world.params) if vary else None)
        finally:
            world.close()
        return
    with open_devices(cfg, sim, cfg.collect.seed) as dev:
        wait_for_sensors(dev, cfg.sound.window)
        drivers, warn = dev.drivers, lambda name, err: log.warning("%s: %s", name, err)
        with Supervisor(drivers, warn, {dev.bus: dev.bus_lock}) as sup:
            yield Rig(driver_robot(cfg, dev, trained), dev.background, WallClock(), lambda: sup.restarts)


def _recorder(recorder: Recorder, rerun: Path | None, out: Path, cfg: Config, lockstep: bool):
    """The dataset's recorder, and beside it the .rrd recording if asked for.

    The recording sits behind the camera workers with the dataset, not on the task: in lockstep
    the silhouettes and frames exist only once the workers have sent them back. In real time it
    drops a tick rather than hold up the loop.
    """
    if rerun is None:
        return recorder
    from dtxd.view.recording import RunRecording, Tee

    return Tee(recorder, RunRecording(rerun, out.stem, cfg.view, wait=lockstep))


def _camera(robot, recorder, cfg: Config, steps: int):
    """The recorder, behind worker processes that render the frames when the world runs in lockstep.

    No more workers than the run has blocks of ticks: a worker costs a second of imports, and
    the blocks go to the workers in turn, so an extra one would get none.
    """
    if isinstance(robot, WorldRobot) and not robot.render:
        workers = min(cfg.collect.camera_workers, -(-steps // BLOCK))
        return DeferredCamera(robot.world, robot.background, cfg.image, recorder, workers)
    return recorder


def _progress(task: ControlTask, total: int, show: Callable[[int, int, dict], None]):
    def on_tick(record: TickRecord, obs: Observation | None) -> None:
        show(record.tick + 1, total, {"hits": task.counters.hits, "overruns": task.counters.overruns})

    return on_tick


class StopSignals:
    """SIGTERM and SIGINT set `received` (the signal's name) and `event` instead of ending the process.

    The control task checks the event every tick, so it stops between ticks and everything is
    closed in order. The handlers before are restored on exit; outside the main thread (where
    Python cannot install handlers) this does nothing.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.received: str | None = None
        self.event = threading.Event()
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: object) -> None:
        self.received = signal.Signals(signum).name  # only a flag: the loop logs and stops
        self.event.set()

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def json_safe(value: object) -> object:
    """Tuples to lists, recursively (Zarr attributes are JSON)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
