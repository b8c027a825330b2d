"""The `dtxd` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dtxd import __version__


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dtxd", description=__doc__)
    p.add_argument("--version", action="version", version=f"dtxd {__version__}")
    p.add_argument("--sim", action="store_true", help="shorthand for `dtxd run --sim`")
    sub = p.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run on the robot, or on the twin with --sim")
    run.add_argument("--sim", action="store_true", help="run on the MuJoCo twin")
    scan = sub.add_parser("scan", help="list serial ports and the Dynamixel servos on them")
    scan.add_argument("--port", action="append", default=[], help="port to scan (repeatable); default: all")
    scan.add_argument("--baud", type=int, action="append", default=[], help="baud rate (repeatable)")
    demo = sub.add_parser("demo", help="scripted swing on the twin: strikes, band peaks, PNGs")
    for q in (run, demo, p):
        q.add_argument("--out", type=Path, default=Path("dtxd-demo"), help="folder for PNG output")
        q.add_argument("--seed", type=int, default=0, help="world seed (noise)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "scan":
        return _scan(args.port, args.baud)
    if args.command == "demo":
        from dtxd import demo

        return demo.main(args.out, args.seed)
    if args.command == "run" or args.sim:
        if not args.sim:
            print("dtxd: the daemon on real hardware is not built yet; use --sim", file=sys.stderr)
            return 2
        from dtxd import demo

        print(
            "dtxd --sim: the daemon (state cache, DTXNET control, Zenoh) is not built yet;\n"
            "running the twin's scripted swing demo instead (`dtxd demo`).",
            file=sys.stderr,
        )
        return demo.main(args.out, args.seed)
    _parser().print_help()
    return 2


def _scan(ports: list[str], bauds: list[int]) -> int:
    from drivers.xm430 import SCAN_BAUDRATES, list_serial_ports, scan

    ports = ports or list_serial_ports()
    if not ports:
        print("no serial ports found (is the U2D2 plugged in? pass --port for a pty)", file=sys.stderr)
        return 1
    print(f"scanning {', '.join(ports)} ...", file=sys.stderr)
    results = scan(ports, tuple(bauds) or SCAN_BAUDRATES)
    for r in results:
        servos = ", ".join(f"ID {i} (model {m})" for i, m in sorted(r.servos.items()))
        print(f"{r.port} at {r.baudrate} bit/s: {servos}")
    if not results:
        print("no servos answered", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
