"""Issue 23 items 3 and 6: a zero outside the encoder, angles outside the joints' physical range,
and a Bus Watchdog shorter than the control tick. On the twins, through the real driver."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dtxd.config import Config, ConfigError, DaemonConfig, ZenohConfig, load
from dtxd.control.build import baseline_policy, build_task, driver_robot
from dtxd.control.controllers import Babbling, Silent
from dtxd.control.devices import open_devices, wait_for_sensors
from dtxd.control.robot import WorldRobot
from dtxd.control.safety import Safety, SafetyConfig
from dtxd.control.task import LockstepClock, WallClock
from dtxd.daemon.service import Daemon
from dtxd.daemon.threaded import running_in_thread
from dtxd.drivers.xm430 import XM430Config, XM430Driver
from dtxd.dtxnet.config import BabbleConfig
from dtxd.perception.image import ImageConfig
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.params import WorldParams
from dtxd.sim.rig import BusPhysics
from tests.support.dxl_sdk import run_for
from tests.support.loopback import free_port

PULSES = 4096 / (2 * math.pi)  # Present Position per rad


def _with_xm430(**changes) -> Config:
    base = Config()
    return dataclasses.replace(base, xm430=dataclasses.replace(base.xm430, **changes))


# -- the zero ---------------------------------------------------------------------------------
@pytest.mark.parametrize("zero", [20480, 4096, -1])
def test_a_zero_position_outside_one_encoder_turn_is_refused(zero: int) -> None:
    with pytest.raises(ValueError, match=rf"xm430\.zero_position must be 0\.\.4095 .*got {zero}"):
        XM430Config(zero_position=zero)


def test_the_config_file_refuses_it_with_a_config_error_naming_the_key(tmp_path) -> None:
    path = tmp_path / "dtxd.toml"
    path.write_text("[xm430]\nzero_position = 20480\n")
    with pytest.raises(ConfigError, match=r"xm430\.zero_position must be 0\.\.4095"):
        load(path)
    path.write_text("[xm430]\nzero_position = 4095\n")
    assert load(path).xm430.zero_position == 4095


# -- the physical range -----------------------------------------------------------------------
def test_the_physical_range_holds_the_hard_stops_and_the_soft_limits() -> None:
    c, p = SafetyConfig(), WorldParams()
    for i, (stop_lo, stop_hi) in enumerate((p.shoulder_range, p.elbow_range)):
        assert c.physical_min[i] < stop_lo < c.theta_min[i] and c.theta_max[i] < stop_hi < c.physical_max[i]
    with pytest.raises(ValueError, match="physical_min"):
        SafetyConfig(physical_min=(0.0, 0.0), physical_max=(0.0, 1.0))


@pytest.mark.parametrize("torque", [0.3, -0.3])
def test_the_arm_driven_into_its_hard_stops_reads_inside_the_physical_range(world, torque: float) -> None:
    safety = Safety()
    with DxlBusTwin((1, 2)) as bus:
        physics = BusPhysics(world, bus)
        d = XM430Driver(XM430Config(port=bus.port, watchdog=127))  # the world runs as fast as it can, not in time
        d.configure()
        d.activate()
        try:
            for _ in range(30):  # 3 s at full torque, as the wrong zero of issue 23 drove it
                d.write((torque, torque))
                run_for(physics, 0.1)
            angle = d.read().angle
        finally:
            d.close()
    stops = np.array([WorldParams().shoulder_range[torque > 0], WorldParams().elbow_range[torque > 0]])
    np.testing.assert_allclose(angle, stops, atol=0.1)  # at the stops
    assert safety.outside_range(angle) == ()


def _task(cfg: Config, dev, controller):
    policy = baseline_policy(cfg, controller)
    return build_task(cfg, driver_robot(cfg, dev, policy.trained), WallClock(), policy)


def _babbling(cfg: Config) -> Babbling:
    """A controller that commands torque every tick: what the safety layer must override."""
    return Babbling(BabbleConfig(), seed=1, horizon=cfg.control.T_control)


def test_a_wrong_zero_is_a_fault_that_holds_zero_torque_in_mode_error() -> None:
    cfg = _with_xm430(zero_position=0)  # inside the encoder, half a turn wrong: the arm reads +pi rad
    with open_devices(cfg, sim=True, seed=5) as dev:
        wait_for_sensors(dev, cfg.sound.window)
        task = _task(cfg, dev, _babbling(cfg))
        records = []
        task.listeners.append(lambda rec, obs: records.append(rec))
        task.run(ticks=10)
        goal = [dev.twins.bus.servo(i).get("goal_current") for i in cfg.xm430.ids]
    assert all(r.mode == "error" for r in records)
    assert "physical range" in records[-1].reason and "zero_position" in records[-1].reason
    assert "joint 1 reads 3.1" in records[-1].reason
    assert all(r.command == [0.0, 0.0] for r in records) and goal == [0, 0]
    assert all(r.predicted is None for r in records)  # nothing planned on angles that are not the arm's


def test_an_angle_outside_the_range_trips_whatever_its_cause_and_clears_with_it() -> None:
    cfg = Config()
    with open_devices(cfg, sim=True, seed=6) as dev:
        wait_for_sensors(dev, cfg.sound.window)
        task = _task(cfg, dev, _babbling(cfg))
        modes: list[tuple[str, str]] = []
        task.on_mode = lambda mode, reason: modes.append((mode, reason))
        bus = dev.twins.bus

        def homing(offset: int) -> None:  # another program wrote the servos' Homing Offset
            with bus.lock:
                for i in cfg.xm430.ids:
                    bus.servo(i).set("homing_offset", offset)

        task.run(ticks=5)
        assert task.mode == "run"
        homing(-round(4.5 * math.pi * PULSES))  # reads about -14 rad, as a zero of 20480 reads -26.5
        task.run(ticks=5)
        assert task.mode == "error" and "physical range" in task.reason
        assert task.last.command == [0.0, 0.0]
        assert [bus.servo(i).get("goal_current") for i in cfg.xm430.ids] == [0, 0]
        homing(0)
        task.run(ticks=5)
        assert task.mode == "run"
    errors = [reason for mode, reason in modes if mode == "error"]
    assert len(errors) == 1, errors  # one report while it lasted, not one per reading


# -- the Bus Watchdog against the tick ----------------------------------------------------------
def _build(cfg: Config, world, clock) -> None:
    robot = WorldRobot(world, ImageConfig(), None, cfg.sound.window, render=False)
    build_task(cfg, robot, clock, baseline_policy(cfg, Silent(2, cfg.control.T_control)))


def test_a_bus_watchdog_shorter_than_three_ticks_is_refused_naming_the_key_and_the_rate(world) -> None:
    cfg = _with_xm430(watchdog=1)
    with pytest.raises(ValueError, match=r"^\[xm430\] watchdog = 1 \(20 ms\) .* 3 control periods at 15 Hz \(200 ms\)"):
        _build(cfg, world, WallClock())
    _build(_with_xm430(watchdog=10), world, WallClock())  # 200 ms: just enough
    _build(cfg, world, LockstepClock())  # in lockstep no servo is driven


def test_the_run_rate_is_what_the_watchdog_is_checked_against(world) -> None:
    slow = dataclasses.replace(Config(), collect=dataclasses.replace(Config().collect, rate=5.0))
    with pytest.raises(ValueError, match=r"watchdog = 25 \(500 ms\) .* at 5 Hz \(600 ms\).* set it to 30 or more"):
        _build(slow, world, WallClock())


def test_the_daemon_refuses_to_run_with_it_in_one_line(tmp_path) -> None:
    base = _with_xm430(watchdog=1)
    cfg = dataclasses.replace(
        base,
        sound=dataclasses.replace(base.sound, v_thre=0.05, v_ref=0.2),
        daemon=DaemonConfig(pattern="off", state_dir=str(tmp_path)),
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
    )
    daemon = Daemon(cfg, sim=True, controller=Silent(2, cfg.control.T_control))
    with pytest.raises(RuntimeError, match=r"did not start: \[xm430\] watchdog = 1"), running_in_thread(daemon):
        pass
