"""A Dynamixel XM430-W210 bus on a pseudo-terminal: Protocol 2.0 servos driving the twin world.

For your own Dynamixel scripts: `python -m dtxd.sim.dxl_twin [--ids 1 2] [--baud B] [--seed N]
[--hardware-error ID=BITS]`
prints the port's path (a link to its pty) on its first line and serves, with the world in
real time, until interrupted. The servos answer at B bit/s only (default 1,000,000, as the
arm's servos are set; a ROBOTIS example's 57600 needs `--baud 57600`). The servos are `sim.dxl_servo` and
`sim.dxl_motor`, the pty server `sim.dxl_server` behind `sim.dxl_bus`, and the world advances
in the one real-time loop, `sim.rig.run_paced`.
"""

from __future__ import annotations

import argparse
import contextlib
import threading

from dtxd.sim.dxl_bus import DEFAULT_BAUDRATE, DxlBusTwin, check_ids
from dtxd.sim.dxl_table import BAUD_RATES
from dtxd.sim.params import ServoParams, WorldParams
from dtxd.sim.rig import BusPhysics, run_paced
from dtxd.sim.world import MOTORS, World


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr and exit 2 (no usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def main(argv: list[str] | None = None) -> int:
    """Serve the bus on a pty with the world in real time, until interrupted."""
    ap = _Parser(prog="python -m dtxd.sim.dxl_twin", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--ids", type=int, nargs="+", default=[1, 2], help=f"servo IDs, {len(MOTORS)} or more (default 1 2)"
    )
    ap.add_argument(
        "--baud",
        type=int,
        default=DEFAULT_BAUDRATE,
        choices=sorted(BAUD_RATES.values()),
        metavar="B",
        help=f"the servos' baud rate, bit/s (default {DEFAULT_BAUDRATE})",
    )
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    ap.add_argument(
        "--hardware-error",
        type=_hardware_error,
        action="append",
        default=[],
        metavar="ID=BITS",
        help="start servo ID with these Hardware Error Status bits latched, e.g. 2=0x20 (overload); repeatable",
    )
    args = ap.parse_args(argv)
    try:
        check_ids(args.ids)
    except ValueError as exc:
        ap.error(f"--ids: {exc}")
    if len(args.ids) < len(MOTORS):
        # The world's joints are each driven by one servo: a bus with fewer would leave one limp.
        ap.error(f"--ids: the world has {len(MOTORS)} motors ({', '.join(MOTORS)}), so give {len(MOTORS)} or more IDs")
    servo = ServoParams()
    # On its own the bus may use the servos' full torque (position moves); dtxd clamps to 0.3 N m.
    world = World(WorldParams(torque_limit=servo.stall_torque), seed=args.seed)
    errors = dict(args.hardware_error)
    if set(errors) - set(args.ids):
        ap.error(f"--hardware-error: no servo {', '.join(map(str, sorted(set(errors) - set(args.ids))))} in --ids")
    twin = DxlBusTwin(tuple(args.ids), stall_torque=servo.stall_torque, baudrate=args.baud, hardware_errors=errors)
    with twin as bus:
        print(bus.port, flush=True)
        physics = BusPhysics(world, bus)
        period = BusPhysics.CHUNK * world.params.timestep
        with contextlib.suppress(KeyboardInterrupt):
            # Nothing sets the stop event: Ctrl-C ends the loop. After a stall of more than ten
            # servo-loop periods the schedule restarts from now.
            run_paced(lambda: physics.advance(BusPhysics.CHUNK), period, threading.Event(), max_lag=10 * period)
    return 0


def _hardware_error(text: str) -> tuple[int, int]:
    """ID=BITS of --hardware-error (BITS in any base Python reads: 32, 0x20, 0b100000)."""
    try:
        dxl_id, bits = (int(x, 0) for x in text.split("="))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not ID=BITS (e.g. 2=0x20)") from None
    if not 1 <= bits <= 0xFF:
        raise argparse.ArgumentTypeError(f"{text!r}: BITS must be 1..255 (Hardware Error Status is one byte)")
    return dxl_id, bits


if __name__ == "__main__":
    raise SystemExit(main())
