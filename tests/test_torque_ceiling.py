"""Issue 33, section 2 item 1: a torque ceiling no config can lift.

`[xm430] torque_constant` and `current_unit` are held to a narrow band around the XM430-W210's
values, the ceiling is computed in Goal Current units, and the servo's Current Limit (38) is
written from `torque_limit` at activation, so the servo itself refuses more. On the servo twin,
through the real driver and dynamixel-sdk; the real torque is the twin's own conversion
(`sim.dxl_motor`: Goal Current x 2.69 mA x 3.0/2.3 N m/A).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dtxd.config import ConfigError, load
from dtxd.drivers.xm430 import (
    CURRENT_UNIT_RANGE,
    TORQUE_CEILING,
    TORQUE_CONSTANT_RANGE,
    XM430Config,
    XM430Driver,
)
from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.dxl_motor import CURRENT_UNIT, TORQUE_CONSTANT
from dtxd.sim.dxl_protocol import ERR_DATA_LIMIT
from dtxd.sim.rig import BusPhysics

PER_UNIT = CURRENT_UNIT * TORQUE_CONSTANT  # N m of real torque per Goal Current unit


@pytest.fixture
def bus(world):
    """Two servo twins, their goals driving the world (BusPhysics)."""
    with DxlBusTwin((1, 2)) as twin:
        twin.physics = BusPhysics(world, twin)
        yield twin


def _activated(bus: DxlBusTwin, **changes) -> XM430Driver:
    d = XM430Driver(XM430Config(port=bus.port, retries=2, **changes))
    d.configure()
    d.activate()
    return d


# -- the constants -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "value"),
    [("torque_constant", 0.5), ("torque_constant", 0.1), ("torque_constant", 10.0), ("current_unit", 1e-4)],
)
def test_constants_outside_the_models_band_are_refused_naming_the_key(tmp_path, key: str, value: float) -> None:
    with pytest.raises(ValueError, match=rf"xm430\.{key} must be in"):
        XM430Config(**{key: value})
    path = tmp_path / "dtxd.toml"
    path.write_text(f"[xm430]\n{key} = {value}\n")
    with pytest.raises(ConfigError, match=rf"xm430\.{key}: must be in"):
        load(path)


def test_the_shipped_values_and_the_bands_edges_load(tmp_path) -> None:
    path = tmp_path / "dtxd.toml"
    for kt, cu in itertools.product(TORQUE_CONSTANT_RANGE, CURRENT_UNIT_RANGE):
        path.write_text(f"[xm430]\ntorque_constant = {kt!r}\ncurrent_unit = {cu!r}\n")
        assert load(path).xm430.torque_constant == kt
    path.write_text("[xm430]\ntorque_constant = 1.3043478260869565\ncurrent_unit = 0.00269\n")
    assert load(path).xm430.current_limit == 85  # 0.298 N m: at most the 0.3 N m of torque_limit


# -- the servo enforces it -----------------------------------------------------------------------
ACCEPTED = [
    {"torque_constant": kt, "current_unit": cu, "torque_limit": limit}
    for kt, cu, limit in itertools.product(TORQUE_CONSTANT_RANGE, CURRENT_UNIT_RANGE, (0.3, TORQUE_CEILING))
] + [{}]


@pytest.mark.parametrize("changes", ACCEPTED, ids=lambda c: ",".join(f"{k}={v:.5g}" for k, v in c.items()) or "default")
def test_no_accepted_config_makes_the_real_torque_exceed_torque_limit(bus, changes: dict) -> None:
    driver = _activated(bus, **changes)
    try:
        limit = driver.config.torque_limit
        for dxl_id in (1, 2):
            current_limit = bus.servo(dxl_id).get("current_limit")
            assert current_limit == driver.config.current_limit  # written at activation
            assert current_limit * PER_UNIT <= limit  # the servo itself holds the arm within torque_limit
            # and not far below it: by 10 % at most (a torque_constant at the band's top) and the rounding
            assert current_limit * PER_UNIT >= limit / (1.1 * 1.01) - PER_UNIT
        for command in [(10.0, -10.0), (limit, -limit), (-limit * 0.999, limit * 0.999), (0.01, -0.01)]:
            driver.write(command)
            driver.read()  # a sync write has no reply: a read after it proves the servos took it
            goal = np.array([bus.servo(i).get("goal_current") for i in (1, 2)])
            real = goal * PER_UNIT
            assert np.all(np.abs(real) <= limit), (changes, command, real)
            assert np.all(np.sign(goal) == np.sign(command))  # still driven, the right way
    finally:
        driver.close()


def test_a_goal_beyond_the_current_limit_is_refused_by_the_servo(bus) -> None:
    """The twin refuses it (Data Limit), as a real XM430 refuses a Goal Current beyond Current Limit (38)."""
    driver = _activated(bus)
    try:
        servo = bus.servo(1)
        assert servo.write(102, (1193).to_bytes(2, "little")) == ERR_DATA_LIMIT  # stall current, 4.2 N m
        assert servo.write(102, (85).to_bytes(2, "little")) == 0
        assert servo.get("goal_current") * PER_UNIT <= driver.config.torque_limit
    finally:
        driver.close()


def test_each_activation_writes_the_current_limit_of_its_torque_limit(bus) -> None:
    _activated(bus).close()
    assert bus.servo(1).get("current_limit") == 85
    driver = _activated(bus, torque_limit=0.2)
    try:
        assert [bus.servo(i).get("current_limit") for i in (1, 2)] == [57, 57] == [driver.config.current_limit] * 2
    finally:
        driver.close()
