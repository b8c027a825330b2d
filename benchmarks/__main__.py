"""Run every benchmark and write one JSON file: `python -m benchmarks [--out FILE] [names...] [options]`.

A benchmark module may take options of its own (`add_arguments(parser)` and `options(args)`,
keywords for its `run`); they are on the command line when it is named, e.g.
`python -m benchmarks scores --seeds 3`.
"""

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
    "scores",
)


def _parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__, add_help=add_help)
    p.add_argument("names", nargs="*", help=f"some of {', '.join(BENCHMARKS)} (default: all)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results.json"))
    p.add_argument("--quick", action="store_true", help="smoke run: a few iterations, figures rough")
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    named, _ = _parser(add_help=False).parse_known_args(argv)  # the names first: their options, then --help
    unknown = sorted(set(named.names) - set(BENCHMARKS))
    if unknown:
        p.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    modules = {name: importlib.import_module(f"benchmarks.{name}") for name in named.names}
    for name, module in modules.items():  # the options of the benchmarks named
        if hasattr(module, "add_arguments"):
            module.add_arguments(p.add_argument_group(name))
    args = p.parse_args(argv)
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    results = {"date": now, "quick": args.quick, **describe()}
    ours = {}
    for name in args.names or BENCHMARKS:
        print(f"benchmark {name} ...", file=sys.stderr, flush=True)
        module = modules.get(name) or importlib.import_module(f"benchmarks.{name}")
        kwargs = module.options(args) if name in modules and hasattr(module, "options") else {}
        ours[name] = module.run(quick=args.quick, **kwargs)
        if args.names:
            command = " ".join(["python -m benchmarks", *(sys.argv[1:] if argv is None else argv)])
            ours[f"{name}_date"], ours[f"{name}_command"] = now, command
            ours[f"{name}_machine"] = describe()["machine"]
        print(json.dumps(ours[name], indent=2), file=sys.stderr)
    if args.names and args.out.exists():  # some benchmarks: update their entries, keep the others' (read now:
        results = json.loads(args.out.read_text())  # another run may have written its own meanwhile)
    results.update(ours)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
