"""Helpers of the servo twin's SDK tests: the twin with its world and a dynamixel-sdk client, reads and writes."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import NamedTuple

from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from dtxd.sim.dxl_bus import DxlBusTwin
from dtxd.sim.params import WorldParams
from dtxd.sim.rig import BusPhysics
from dtxd.sim.world import World

CHUNK_S = BusPhysics.CHUNK / 600.0  # one servo-loop update of the world: 4 physics steps


class Rig(NamedTuple):
    """The twin bus, the world behind it, and an SDK client on the bus's pty."""

    bus: DxlBusTwin
    physics: BusPhysics
    world: World
    port: PortHandler
    ph: PacketHandler


@contextlib.contextmanager
def twin_rig() -> Iterator[Rig]:
    """The twin with full servo torque (as `python -m dtxd.sim.dxl_twin` has it) and an SDK client at 1 Mbit/s."""
    world = World(WorldParams(torque_limit=3.0))
    try:
        with DxlBusTwin((1, 2)) as bus:
            physics = BusPhysics(world, bus)
            port, ph = PortHandler(bus.port), PacketHandler(2.0)
            assert port.openPort()  # the SDK's default 1 Mbit/s: the rate the arm's servos are set to
            try:
                yield Rig(bus, physics, world, port, ph)
            finally:
                port.closePort()
    finally:
        world.close()


def pulses(angle: float) -> int:
    """Present Position of a joint angle (rad)."""
    return 2048 + round(angle / (2 * math.pi) * 4096)


def write(ph: PacketHandler, port: PortHandler, dxl_id: int, addr: int, size: int, value: int) -> int:
    """A WRITE through the SDK; returns the status packet's error byte (the transfer must work)."""
    fn = {1: ph.write1ByteTxRx, 2: ph.write2ByteTxRx, 4: ph.write4ByteTxRx}[size]
    result, error = fn(port, dxl_id, addr, value & ((1 << (8 * size)) - 1))
    assert result == COMM_SUCCESS, ph.getTxRxResult(result)
    return error


def read(ph: PacketHandler, port: PortHandler, dxl_id: int, addr: int, size: int) -> int:
    """A READ through the SDK, as a signed value (the status must carry no error)."""
    fn = {1: ph.read1ByteTxRx, 2: ph.read2ByteTxRx, 4: ph.read4ByteTxRx}[size]
    value, result, error = fn(port, dxl_id, addr)
    assert (result, error) == (COMM_SUCCESS, 0), (ph.getTxRxResult(result), error)
    return value - (1 << (8 * size)) if value >= 1 << (8 * size - 1) else value


def run_for(physics: BusPhysics, seconds: float) -> None:
    """Advance the world by whole servo-loop updates (so a profile's time is exact)."""
    physics.advance(BusPhysics.CHUNK * round(seconds / CHUNK_S))
