"""Run every benchmark and write one JSON file: `python -m benchmarks [--out FILE] [names...]`."""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import sys
from pathlib import Path

from benchmarks.machine import describe

BENCHMARKS = (
    "sim_speed",
    "bus_cycle",
    "servo_reply",
    "camera_latency",
    "mic_latency",
    "train_speed",
    "control_step",
    "eval_wall",
    "collect_wall",
    "collect_clocks",
    "target_timing",
    "daemon_soak",
    "loaded_soak",
    "fault_suite",
    "ranking",
    "ensemble_timing",
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    p.add_argument("names", nargs="*", help=f"some of {', '.join(BENCHMARKS)} (default: all)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results.json"))
    p.add_argument("--quick", action="store_true", help="smoke run: a few iterations, figures rough")
    args = p.parse_args(argv)
    unknown = sorted(set(args.names) - set(BENCHMARKS))
    if unknown:
        p.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    results = {"date": now, "quick": args.quick, **describe()}
    if args.names and args.out.exists():  # some benchmarks: update their entries, keep the others'
        results = json.loads(args.out.read_text())
    for name in args.names or BENCHMARKS:
        print(f"benchmark {name} ...", file=sys.stderr, flush=True)
        results[name] = importlib.import_module(f"benchmarks.{name}").run(quick=args.quick)
        if args.names:
            results[f"{name}_date"], results[f"{name}_command"] = now, " ".join(["python -m benchmarks", *sys.argv[1:]])
            results[f"{name}_machine"] = describe()["machine"]
        print(json.dumps(results[name], indent=2), file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
