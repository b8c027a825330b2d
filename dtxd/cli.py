"""The `dtxd` command line: the daemon, data collection, training and tools."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import logging
import os
import sys
from pathlib import Path

from dtxd import __version__

TYPES_ALL = ("1-", "2-", "3-", "1+", "2+", "3+")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dtxd", description=__doc__)
    p.add_argument("--version", action="version", version=f"dtxd {__version__}")
    p.add_argument("--sim", action="store_true", help="shorthand for `dtxd run --sim`")
    p.add_argument("--config", type=Path, help="TOML config file (default: built-in defaults)")
    # The global options are accepted after the subcommand too (`dtxd run --config F`, as the
    # systemd unit writes it). SUPPRESS keeps a value given before the subcommand.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", type=Path, default=argparse.SUPPRESS, help="TOML config file")
    sub = p.add_subparsers(dest="command", parser_class=_subparser(common))

    run = sub.add_parser("run", help="the daemon: on the robot, or on the twin with --sim")
    run.add_argument("--sim", action="store_true", help="run on the MuJoCo twin, in real time")
    run.add_argument("--pattern", choices=("constant", "random", "off"), help="target generator at start")
    run.add_argument("--seconds", type=float, help="stop after this long (default: until SIGTERM/Ctrl-C)")
    for q in (run, p):
        q.add_argument("--seed", type=int, default=0, help="seed of the twin's noise and of the random pattern")
        q.add_argument(
            "--override-checkpoint",
            action="store_true",
            help="use [image], [sound] v_thre/v_ref and [collect] rate where they differ from the checkpoint's",
        )
        q.add_argument(
            "--status-every",
            type=float,
            help="seconds between status lines on stderr (default: 5 on a terminal, off under systemd; 0: off)",
        )

    demo = sub.add_parser("demo", help="scripted swing on the twin: strikes, band peaks, PNGs")
    demo.add_argument("--out", type=Path, default=Path("dtxd-demo"), help="folder for PNG output")
    demo.add_argument("--seed", type=int, default=0, help="world seed (noise)")

    ev = sub.add_parser("eval", help="the paper's experiments on the twin: controllers x target generations")
    ev.add_argument("--controllers", default="all", help="comma list of silent,type0,1-,...,3+,oracle or all")
    ev.add_argument("--targets", default="constant,random", help="comma list of constant,random")
    ev.add_argument("--minutes", type=float, default=1.0, help="control time per run (default 1)")
    ev.add_argument("--seed", type=int, default=0, help="first world and target seed, the same for every controller")
    ev.add_argument("--seeds", type=int, default=1, help="seeds per run: seed, seed + 1, ... (default 1)")
    ev.add_argument("--lockstep", action="store_true", help="drive the world directly, as fast as it goes")
    ev.add_argument("--jobs", type=int, help="lockstep runs side by side (default: one per CPU; real time: 1)")
    ev.add_argument("--models", type=Path, default=Path("models"), help="folder of the dtxnet-<type>.pt")
    ev.add_argument("--out", type=Path, default=Path("eval"), help="table, JSON and plots (default eval/)")
    ev.add_argument("--oracle-samples", type=int, default=32, help="world rollouts per tick of the oracle (32)")
    ev.add_argument(
        "--rerun",
        nargs="?",
        const="",
        metavar="PATH",
        help="record each run as .rrd (rerun): into folder PATH (default OUT/rerun/), or file PATH.rrd for one run",
    )

    target = sub.add_parser("target", help="schedule a hit (client of a running daemon)")
    target.add_argument("--volume", type=float, required=True, help="task state o of the hit, 0..2")
    when = target.add_mutually_exclusive_group(required=True)
    when.add_argument("--in", dest="in_", type=float, help="seconds from now")
    when.add_argument("--at", type=float, help="UNIX time (s)")
    pattern = sub.add_parser("pattern", help="switch the target generator (client)")
    pattern.add_argument("name", choices=("constant", "random", "off"))
    pattern.add_argument("--seed", type=int, default=0)
    estop = sub.add_parser("estop", help="torque off until cleared (client)")
    estop.add_argument("--clear", action="store_true", help="clear the e-stop")
    sub.add_parser("status", help="the daemon's mode, model, health and counters (client)")
    watch = sub.add_parser("watch", help="live view of targets, predictions, sound, commands, timing (client)")
    watch.add_argument("--seconds", type=float, help="stop after this long")
    view = sub.add_parser("view", help="live view in the rerun viewer: camera, silhouette, joints, o, timing (client)")
    view.add_argument("--save", type=Path, help="record into this .rrd file instead of showing (headless)")
    view.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    view.add_argument("--web", action="store_true", help="serve the web viewer even where there is a display")
    view.add_argument("--web-port", type=int, default=9090, help="HTTP port of the web viewer (9090)")
    view.add_argument("--grpc-port", type=int, default=9876, help="port the viewer takes the data from (9876)")
    for q in (target, pattern, estop, sub.choices["status"], watch, view):
        q.add_argument("--robot", help="the daemon's robot id (default: the only one alive)")

    scan = sub.add_parser("scan", help="list serial ports and the Dynamixel servos on them")
    scan.add_argument("--port", action="append", default=[], help="port to scan (repeatable); default: all")
    scan.add_argument("--baud", type=int, action="append", default=[], help="baud rate (repeatable)")

    collect = sub.add_parser("collect", help="record random-torque babbling through the drivers")
    collect.add_argument("--sim", action="store_true", help="on the twin (the world runs in real time)")
    collect.add_argument("--lockstep", action="store_true", help="with --sim: drive the world directly, faster")
    collect.add_argument("--steps", type=int, help="steps at 15 Hz (default [collect] steps = 4500)")
    collect.add_argument("--seed", type=int, help="seed of the random walk and the twin (default [collect] seed)")
    collect.add_argument("--out", type=Path, help="dataset path (default: <[collect] out>/babble-<time>.zarr)")
    collect.add_argument(
        "--controller",
        metavar="MODEL",
        help="record a DTXNET checkpoint's control instead of babbling, or the oracle's (`oracle`, with --lockstep)",
    )
    collect.add_argument("--targets", default="random", help="with --controller: constant or random (default random)")
    collect.add_argument(
        "--noise", type=float, default=0.0, help="with --controller: N m of Gaussian exploration noise"
    )
    collect.add_argument(
        "--rerun",
        nargs="?",
        const="",
        metavar="PATH",
        help="also record the run as .rrd (rerun): file PATH.rrd, or into folder PATH (default: beside the dataset)",
    )

    calibrate = sub.add_parser("calibrate", help="v_thre and v_ref from recorded runs, into the config file")
    calibrate.add_argument("datasets", type=Path, nargs="+")
    calibrate.add_argument("--write", type=Path, help="TOML file to store them in (default: --config)")

    train = sub.add_parser("train", help="train DTXNET types on recorded runs")
    train.add_argument("datasets", type=Path, nargs="+", help="one or more .zarr runs")
    train.add_argument("--type", default="3+", help="1-, 2-, 3-, 1+, 2+, 3+ or all (default 3+)")
    train.add_argument("--epochs", type=int, help="default [train] epochs = 100")
    train.add_argument("--seed", type=int, help="default [train] seed")
    train.add_argument("--out", type=Path, default=Path("models"), help="checkpoints and report (default models/)")
    train.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    return p


def _subparser(common: argparse.ArgumentParser) -> type[argparse.ArgumentParser]:
    """A subcommand parser class that inherits the global options of `common`."""

    class Sub(argparse.ArgumentParser):
        def __init__(self, **kwargs) -> None:
            super().__init__(**kwargs, parents=[common])

    return Sub


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args = _parser().parse_args(argv)
    try:
        return _dispatch(args)
    except Exception as exc:
        if not isinstance(exc, _expected_errors()):
            raise
        print(f"dtxd: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dtxd: interrupted", file=sys.stderr)
        return 130


def _expected_errors() -> tuple[type[Exception], ...]:
    """The errors that end a command with a message, not a traceback: bad input, missing hardware.

    Config, dataset and checkpoint errors are ValueErrors. The others come from modules a command
    may never load, so only those already imported are named: `dtxd status` need not load torch.
    """
    names = {"drivers.base": "DriverError", "dtxd.clients.client": "ClientError", "dtxd.transport": "BridgeError"}
    return (ValueError, *(getattr(sys.modules[m], n) for m, n in names.items() if m in sys.modules))


def _dispatch(args: argparse.Namespace) -> int:
    handlers = {
        "scan": _scan,
        "demo": _demo,
        "collect": _collect,
        "calibrate": _calibrate,
        "train": _train,
        "eval": _eval,
        "target": _client,
        "pattern": _client,
        "estop": _client,
        "status": _client,
        "watch": _client,
        "view": _client,
    }
    if args.command in handlers:
        return handlers[args.command](args)
    if args.command == "run" or args.sim:
        return _run(args)
    _parser().print_help()
    return 2


def _load_config(args: argparse.Namespace):
    from dtxd import config

    return config.load(args.config)


def _run(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from dtxd.daemon.logs import tag_with_mode
    from dtxd.daemon.service import Daemon
    from dtxd.daemon.statusline import Tally, report

    cfg = _load_config(args)
    if getattr(args, "pattern", None):
        cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, pattern=args.pattern))
    daemon = Daemon(cfg, sim=args.sim, seed=args.seed, override_checkpoint=args.override_checkpoint)
    tag_with_mode(daemon)
    every = args.status_every
    if every is None:  # systemd's journal gets the mode changes, a person at a terminal a line every 5 s
        every = 5.0 if sys.stderr.isatty() and "INVOCATION_ID" not in os.environ else 0.0
    tally = Tally()
    daemon.tick_listeners.append(tally)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if getattr(args, "seconds", None):
            loop.call_later(args.seconds, stop.set)
        reporting = asyncio.create_task(report(daemon, tally, every, stop)) if every > 0 else None
        await daemon.run(stop)
        if reporting is not None:
            await reporting

    asyncio.run(main())
    return 0


def _eval(args: argparse.Namespace) -> int:
    from dtxd.experiments.eval_report import TARGETS
    from dtxd.experiments.evaluate import CONTROLLERS, evaluate

    controllers = list(CONTROLLERS) if args.controllers == "all" else args.controllers.split(",")
    if args.controllers == "all" and not args.lockstep:
        controllers.remove("oracle")  # it plans on the world itself: lockstep only
    targets = args.targets.split(",")
    bad = [c for c in controllers if c not in CONTROLLERS] + [t for t in targets if t not in TARGETS]
    if bad:
        raise ValueError(f"unknown controller or target generation: {', '.join(bad)}")
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    from dtxd.experiments.oracle import OracleConfig

    seeds = list(range(args.seed, args.seed + args.seeds))
    oracle = OracleConfig(samples=args.oracle_samples, seed=args.seed)
    cfg = _load_config(args)
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1) if args.lockstep else 1
    evaluate(
        cfg, controllers, targets, args.minutes, seeds, args.out, args.models, oracle, args.lockstep, jobs, args.rerun
    )
    print((args.out / "results.md").read_text())
    return 0


def _client(args: argparse.Namespace) -> int:
    import json

    from dtxd.clients import client

    zcfg = _load_config(args).zenoh
    if args.command == "watch":
        client.watch(zcfg, args.robot, seconds=args.seconds)
        return 0
    if args.command == "view":
        from dtxd.view.viewer import view

        view(zcfg, args.robot, args.save, args.seconds, args.web, args.web_port, args.grpc_port)
        return 0
    key, doc = {
        "target": lambda: (
            "cmd/target",
            {"volume": args.volume, **({"in": args.in_} if args.in_ is not None else {"at": args.at})},
        ),
        "pattern": lambda: ("cmd/pattern", {"pattern": args.name, "seed": args.seed}),
        "estop": lambda: ("cmd/estop", {"estop": not args.clear}),
        "status": lambda: ("status", None),
    }[args.command]()
    print(json.dumps(client.request(zcfg, args.robot, key, doc), indent=2))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from dtxd.experiments import demo

    return demo.main(args.out, args.seed)


def _collect(args: argparse.Namespace) -> int:
    from dtxd import progress
    from dtxd.offline.collect import ORACLE, ControlRun, collect
    from dtxd.view.recording import rrd_path

    cfg = _load_config(args)
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, collect=dataclasses.replace(cfg.collect, seed=args.seed))
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    kind = "babble" if args.controller is None else f"control-{args.targets}"
    out = args.out or Path(cfg.collect.out) / f"{kind}-{'sim-' if args.sim else ''}{stamp}.zarr"
    control = None
    if args.controller is not None:
        model = ORACLE if args.controller == ORACLE else Path(args.controller)
        control = ControlRun(model, args.targets, args.noise)
    elif args.noise or args.targets != "random":
        raise ValueError("--targets and --noise choose what a --controller does: give --controller MODEL")
    rerun = rrd_path(args.rerun, out.with_suffix(".rrd"), out.stem) if args.rerun is not None else None
    out.parent.mkdir(parents=True, exist_ok=True)
    with progress.ticks("collect") as show:
        collect(cfg, out, args.sim, args.steps, show, args.lockstep, rerun, control)
    print(out)
    if rerun is not None:
        print(rerun)
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from dtxd.config import store_calibration
    from dtxd.dataset import open_run
    from dtxd.perception.task import calibrate

    target = args.write or args.config
    if target is None:
        raise ValueError("give --config FILE or --write FILE: the calibration is stored in a config file")
    cal = calibrate(np.concatenate([open_run(p).arrays["v"] for p in args.datasets]))
    store_calibration(target, cal)
    print(f"v_thre = {cal.v_thre:.6g}, v_ref = {cal.v_ref:.6g} -> [sound] of {target}")
    return 0


def _train(args: argparse.Namespace) -> int:
    import torch

    from dtxd.dtxnet.pipeline import train_types

    cfg = _load_config(args)
    types = list(TYPES_ALL) if args.type == "all" else [args.type]
    bad = [t for t in types if t not in TYPES_ALL]
    if bad:
        raise ValueError(f"--type must be one of {', '.join(TYPES_ALL)} or all, got {args.type}")
    train_cfg = dataclasses.replace(cfg.train, device=args.device)
    for key in ("epochs", "seed"):
        if getattr(args, key) is not None:
            train_cfg = dataclasses.replace(train_cfg, **{key: getattr(args, key)})
    calibration = cfg.sound.calibration()
    if calibration is None:
        raise ValueError("no sound calibration in the config: run `dtxd calibrate DATASET --config FILE` first")
    torch.set_num_threads(train_cfg.threads)
    summary = train_types(args.datasets, types, args.out, train_cfg, calibration, cfg.image)
    for kind, s in summary.items():
        print(f"{kind}: lowest validation L_o {s['best_val_L_o']:.4f} at epoch {s['best_epoch']}")
    print(f"report: {args.out / 'report.md'}")
    return 0


def _scan(args: argparse.Namespace) -> int:
    from drivers.xm430_port import SCAN_BAUDRATES, list_serial_ports, scan

    ports = args.port or list_serial_ports()
    if not ports:
        print("no serial ports found (is the U2D2 plugged in? pass --port for a pty)", file=sys.stderr)
        return 1
    print(f"scanning {', '.join(ports)} ...", file=sys.stderr)
    results = scan(ports, tuple(args.baud) or SCAN_BAUDRATES, skip_unopenable=not args.port)
    for r in results:
        servos = ", ".join(f"ID {i} (model {m})" for i, m in sorted(r.servos.items()))
        print(f"{r.port} at {r.baudrate} bit/s: {servos}")
    if not results:
        print("no servos answered", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
