"""The `dtxd` command line: the daemon, data collection, training and tools."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from dtxd import __version__
from dtxd.daemon.logs import LEVELS, prefixed, say, under_journal
from dtxd.daemon.logs import set_level as set_log_level
from dtxd.daemon.logs import setup as setup_logging

TYPES_ALL = ("1-", "2-", "3-", "1+", "2+", "3+")
VARY_HELP = "with --lockstep: a twin varied by the seed (gear losses, link stiffness, drum place, noise; hardware.md)"


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose usage errors on stderr carry their priority (err) under the journal."""

    def _print_message(self, message: str, file=None) -> None:
        if message and (file is None or file is sys.stderr) and under_journal():  # None: argparse's stderr
            message = prefixed(message.rstrip("\n"), 3) + "\n"
        super()._print_message(message, file)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dtxd", description=__doc__)
    p.add_argument("--version", action="version", version=f"dtxd {__version__}")
    p.add_argument("--sim", action="store_true", help="shorthand for `dtxd run --sim`")
    p.add_argument("--config", type=Path, help="TOML config file (default: $DTXD_CONFIG, else /etc/dtxd/dtxd.toml)")
    p.add_argument("--log-level", choices=LEVELS, help="log level (default [daemon] log_level, info)")
    # The global options are accepted after the subcommand too (`dtxd run --config F`, as the
    # systemd unit writes it). SUPPRESS keeps a value given before the subcommand.
    common = _Parser(add_help=False)
    common.add_argument("--config", type=Path, default=argparse.SUPPRESS, help="TOML config file")
    levels = {"choices": LEVELS, "help": "log level: debug, info, warning, error (default [daemon] log_level, info)"}
    common.add_argument("--log-level", default=argparse.SUPPRESS, **levels)
    sub = p.add_subparsers(dest="command", parser_class=_subparser(common))

    run = sub.add_parser(
        "run",
        help="the daemon: on the robot, or on the twin with --sim",
        description="The daemon. SIGTERM, SIGHUP and Ctrl-C stop it cleanly (torque off, exit 0); SIGHUP does"
        " not reload. Other catchable fatal signals (SIGQUIT, SIGUSR1, SIGUSR2, ...) stop it the same way,"
        " then it exits 128 + the signal's number.",
    )
    run.add_argument("--sim", action="store_true", help="run on the MuJoCo twin, in real time")
    run.add_argument("--pattern", choices=("constant", "random", "off"), help="target generator at start")
    run.add_argument("--seconds", type=float, help="stop after this long (default: until SIGTERM, SIGHUP or Ctrl-C)")
    run.add_argument(
        "--clock-offset",
        type=float,
        default=0.0,
        metavar="S",
        help="with --sim: the twin's wall clock runs S s ahead (negative: behind), to test clock sync",
    )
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
    ev.add_argument(
        "--targets",
        default="constant,random",
        help="comma list of constant, random and score:FILE.mid[:PART] (a MIDI score, PART as play's --part KEY)",
    )
    ev.add_argument("--volume", metavar="LOW:HIGH", help="o of velocities 1 and 127 for score targets (0.4:1.6)")
    ev.add_argument("--minutes", type=float, default=1.0, help="control time per run (default 1)")
    ev.add_argument("--seed", type=int, default=0, help="first world and target seed, the same for every controller")
    ev.add_argument("--seeds", type=int, default=1, help="seeds per run: seed, seed + 1, ... (default 1)")
    ev.add_argument("--lockstep", action="store_true", help="drive the world directly, as fast as it goes")
    ev.add_argument("--jobs", type=int, help="lockstep runs side by side (default: one per CPU; real time: 1)")
    ev.add_argument("--models", type=Path, help="folder of the dtxnet-<type>.pt (default: the shipped ones)")
    ev.add_argument("--out", type=Path, default=Path("eval"), help="table, JSON and plots (default eval/)")
    ev.add_argument("--oracle-samples", type=int, default=32, help="world rollouts per tick of the oracle (32)")
    ev.add_argument("--vary", action="store_true", help=VARY_HELP)
    ev.add_argument(
        "--rerun",
        nargs="?",
        const="",
        metavar="PATH",
        help="record each run as .rrd (rerun): into folder PATH (default OUT/rerun/), or file PATH.rrd for one run",
    )

    rank = sub.add_parser("rank", help="how well checkpoints rank command sequences against the twin's truth")
    rank.add_argument("checkpoints", type=Path, nargs="+", metavar="CHECKPOINT", help="DTXNET checkpoints to score")
    rank.add_argument("--seed", type=int, default=0, help="first seed of the visiting runs (default 0)")
    rank.add_argument("--seeds", type=int, default=3, help="visiting runs: seed, seed + 1, ... (default 3)")
    rank.add_argument("--states", type=int, default=40, help="branched states per seed (default 40)")
    rank.add_argument("--jobs", type=int, help="seeds side by side, in processes of their own (default: one per CPU)")
    rank.add_argument("--json", type=Path, metavar="OUT", help="write the whole document, every state's figures too")

    target = sub.add_parser("target", help="schedule a hit, or clear the schedule (client of a running daemon)")
    target.add_argument("--volume", type=float, help="task state o of the hit, 0..2 (with --in or --at)")
    when = target.add_mutually_exclusive_group(required=True)
    when.add_argument("--in", dest="in_", type=float, help="seconds from now")
    when.add_argument("--at", type=float, help="UNIX time (s)")
    when.add_argument("--clear", action="store_true", help="remove the clients' future hits (with --sender: its)")
    target.add_argument("--sender", help="the client's id: kept with the hit, or whose hits --clear removes")
    pattern = sub.add_parser("pattern", help="switch the target generator (client)")
    pattern.add_argument("name", choices=("constant", "random", "off"))
    pattern.add_argument("--seed", type=int, default=0)
    estop = sub.add_parser("estop", help="torque off until cleared (client)")
    estop.add_argument("--clear", action="store_true", help="clear the e-stop")
    status = sub.add_parser("status", help="the daemon's mode, model, health and counters (client)")
    status.add_argument("--all", action="store_true", help="every live robot: mode, model, clock offset, last tick")
    watch = sub.add_parser("watch", help="live view of targets, predictions, sound, commands, timing (client)")
    watch.add_argument("--seconds", type=float, help="stop after this long")
    view = sub.add_parser("view", help="live view in the rerun viewer: camera, silhouette, joints, o, timing (client)")
    view.add_argument("--save", type=Path, help="record into this .rrd file instead of showing (headless)")
    view.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    view.add_argument("--web", action="store_true", help="serve the web viewer even where there is a display")
    view.add_argument("--web-port", type=int, default=9090, help="HTTP port of the web viewer (9090)")
    view.add_argument("--grpc-port", type=int, default=9876, help="port the viewer takes the data from (9876)")
    for q in (target, pattern, estop, sub.choices["status"], watch, view):
        q.add_argument("--robot", type=_robot_id, help="the daemon's robot id (default: the only one alive)")
    play = sub.add_parser("play", help="play a MIDI score on one or more arms, in time (client)")
    play.add_argument("file", type=Path, help="a Standard MIDI File (.mid)")
    play.add_argument("--robot", type=_robot_id, action="append", default=[], help="plays every note (repeatable)")
    play.add_argument(
        "--part", action="append", default=[], metavar="KEY:ROBOT", help="KEY: #N (track), a note number, a track name"
    )
    play.add_argument("--loop", action="store_true", help="play the score again and again until Ctrl-C")
    play.add_argument("--tempo", type=float, default=1.0, help="speed factor on the file's tempo (default 1)")
    play.add_argument("--start", type=int, default=1, metavar="BAR", help="start at this bar (default 1)")
    play.add_argument(
        "--volume",
        metavar="LOW:HIGH",
        help="o of velocities 1 and 127 (default 0.4:1.6), or model: 127 the loudest strike the model lands",
    )
    play.add_argument("--lead", type=float, default=2.0, metavar="S", help="s before the first note (default 2)")
    play.add_argument("--skip-unplayable", action="store_true", help="drop the strikes too close to play, and say so")
    router = sub.add_parser(
        "router",
        help="a Zenoh router for a fleet of daemons",
        description="A Zenoh router (eclipse-zenoh's router mode) until SIGINT or SIGTERM. Here --config FILE is"
        " a zenohd JSON5 config, not a TOML one; --listen endpoints replace its own (default tcp/127.0.0.1:7447).",
    )
    router.add_argument("--listen", action="append", default=[], metavar="EP", help="endpoint (repeatable)")

    scan = sub.add_parser("scan", help="list serial ports and the Dynamixel servos on them")
    scan.add_argument("--port", action="append", default=[], help="port to scan (repeatable); default: all")
    scan.add_argument("--baud", type=int, action="append", default=[], help="baud rate (repeatable)")
    servo = sub.add_parser("servo", help="servo bring-up: setup (ID, baud, mode), zero (0 rad), range, jog")
    servo_do = servo.add_subparsers(dest="servo_action", required=True)
    setup = servo_do.add_parser("setup", help="find the servos, set ID, baud rate, current mode, return delay")
    setup.add_argument("--port", help="the servos' port (default [xm430] port)")
    setup.add_argument("--ids", help="IDs to give, in the order of the found IDs, e.g. 1,2 (default [xm430] ids)")
    setup.add_argument("--baudrate", type=int, help="baud rate to set, bit/s (default [xm430] baudrate)")
    setup.add_argument("--scan-baud", type=int, action="append", default=[], help="look at this rate only (repeatable)")
    servo_do.add_parser("zero", help="torque off; the pose the arm is held in becomes 0 rad (Homing Offset, config)")
    srange = servo_do.add_parser("range", help="torque off; the joints moved by hand to their limits: soft limits")
    srange.add_argument("--margin", type=float, default=0.1, help="rad kept inside each limit seen (default 0.1)")
    srange.add_argument("--seconds", type=float, help="sample this long instead of until Enter (scripts)")
    jog = servo_do.add_parser("jog", help="a short small torque pulse on each joint: which way it turns")
    jog.add_argument("--torque", type=float, default=0.06, help="N m of each pulse (default 0.06)")
    jog.add_argument("--seconds", type=float, default=0.2, help="s of each pulse (default 0.2)")
    jog.add_argument("--yes", action="store_true", help="do not ask: no confirmation, no direction questions")
    sub.add_parser("cameras", help="list the RealSense cameras: serial, firmware, USB type")
    sub.add_parser("mics", help="list the audio input devices, marking the one [mic] device selects")
    camera = sub.add_parser("camera", help="camera bring-up: background (the empty scene the silhouettes need)")
    camera_do = camera.add_subparsers(dest="camera_action", required=True)
    background = camera_do.add_parser("background", help="the median of N frames with the arm out of view, stored")
    background.add_argument("--frames", type=int, default=30, help="frames to take the median of (default 30)")
    background.add_argument("--yes", action="store_true", help="the arm is out of view already: do not ask")
    twin = sub.add_parser("twin", help="the twins as a stand-alone robot that serves only addresses (rehearsal)")
    twin.add_argument(
        "twin_args",
        nargs=argparse.REMAINDER,
        help="DIR [--seed N] [--ids ...] [--factory-new] | DIR --arm out|in, --unplug/--plug JOINT, --sweep, --joints",
    )
    service = sub.add_parser("service", help="install or remove the systemd unit, the udev rules and the config")
    service.add_argument("action", choices=("install", "uninstall"))
    service.add_argument("--user", default="dtxd", help="the user the daemon runs as (default dtxd)")
    service.add_argument("--adapter-serial", default="", help="the U2D2's USB serial, for the udev rule")
    service.add_argument("--print", dest="print_only", action="store_true", help="show the files, write nothing")
    service.add_argument("--root", type=Path, default=Path("/"), help=argparse.SUPPRESS)  # the tests' folder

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
    collect.add_argument("--vary", action="store_true", help=VARY_HELP)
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
    train.add_argument(
        "--history", type=int, help="ticks of s, o, u f_init sees, beyond the paper (default [train] history = 1)"
    )
    train.add_argument("--out", type=Path, default=Path("models"), help="checkpoints and report (default models/)")
    train.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    return p


def _robot_id(value: str) -> str:
    """--robot as a robot id: "*" or "$*" would be Zenoh wildcards, matching other robots' keys."""
    from dtxd.settings import check_robot_id

    try:
        return check_robot_id(value, "--robot")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _subparser(common: argparse.ArgumentParser) -> type[argparse.ArgumentParser]:
    """A subcommand parser class that inherits the global options of `common`."""

    class Sub(_Parser):
        def __init__(self, **kwargs) -> None:
            super().__init__(**kwargs, parents=[common])

    return Sub


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(_sim_is_run(sys.argv[1:] if argv is None else list(argv)))
    setup_logging(args.log_level or "info")
    try:
        return _dispatch(args)
    except Exception as exc:
        code = exit_code(exc)
        if code is None:
            raise
        say(_error_line(exc))  # under the journal at err (<3>), as a traceback's lines are
        return code
    except KeyboardInterrupt:
        say("dtxd: interrupted", 5)  # notice
        return 130


def _sim_is_run(argv: list[str]) -> list[str]:
    """`dtxd --sim ...` as `dtxd run --sim ...`, so that run's options (--seconds, --pattern) parse.

    Without a subcommand the top-level parser would read `--seconds 5` as the subcommand "5".
    """
    if "--sim" not in argv or any(a in _COMMANDS for a in argv):
        return argv
    return ["run", *argv]


# The subcommands of _parser (tests/test_bad_input.py checks that they agree).
_COMMANDS = frozenset(
    {"run", "demo", "eval", "target", "pattern", "estop", "status", "watch", "view", "scan", "collect", "calibrate"}
    | {"train", "servo", "cameras", "mics", "camera", "twin", "service", "play", "router", "rank"}
)


# Exit codes of sysexits.h (docs/install.md "Exit codes"), so that systemd and scripts tell the
# causes apart: the unit does not restart a bad config (RestartPreventExitStatus=78). The first
# class that matches wins, most specific first. The classes are looked up among the modules
# already imported: `dtxd status` need not load torch to name a checkpoint error.
EX_DATAERR, EX_UNAVAILABLE, EX_CANTCREAT, EX_CONFIG = 65, 69, 73, 78
EXIT_CODES = (
    ("dtxd.transport", "ZenohConfigError", EX_CONFIG),
    ("dtxd.settings", "ConfigError", EX_CONFIG),
    ("dtxd.install", "InstallError", EX_CANTCREAT),
    ("dtxd.dataset", "DatasetError", EX_DATAERR),
    ("dtxd.dtxnet.checkpoint", "CheckpointError", EX_DATAERR),
    ("dtxd.clients.score", "ScoreError", EX_DATAERR),
    ("dtxd.drivers.base", "DriverError", EX_UNAVAILABLE),
    ("dtxd.transport", "BridgeError", EX_UNAVAILABLE),
    ("dtxd.clients.client", "CommandRefused", EX_DATAERR),
    ("dtxd.clients.client", "ClientError", EX_UNAVAILABLE),
    ("builtins", "ValueError", EX_CONFIG),  # a value the config or the command line got wrong
)


def exit_code(exc: BaseException) -> int | None:
    """The exit code of an error that ends a command with one line; None: a bug, for its traceback."""
    if isinstance(exc, ModuleNotFoundError) and _extra_of(exc):
        return EX_UNAVAILABLE
    for module, name, code in EXIT_CODES:
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None and isinstance(exc, cls):
            return code
    return None


# The optional dependencies by their import name, and the extra of pyproject.toml that installs each.
EXTRAS = {"mujoco": "sim", "rerun": "view", "mido": "midi", "pyrealsense2": "camera"}


def _extra_of(exc: ModuleNotFoundError) -> str | None:
    """The extra whose package is missing, or None for any other missing module (a bug: a traceback)."""
    return EXTRAS.get((exc.name or "").split(".")[0])


def _error_line(exc: Exception) -> str:
    """The one line a handled error gets; a missing extra names what to install."""
    extra = _extra_of(exc) if isinstance(exc, ModuleNotFoundError) else None
    if extra is not None:
        return f"dtxd: error: this needs the [{extra}] extra ({exc.name} is not installed): pip install 'dtxd[{extra}]'"
    return f"dtxd: error: {exc}"


def _dispatch(args: argparse.Namespace) -> int:
    handlers = {
        "scan": _scan,
        "servo": _servo,
        "cameras": _cameras,
        "mics": _mics,
        "camera": _camera,
        "twin": _twin,
        "service": _service,
        "demo": _demo,
        "collect": _collect,
        "calibrate": _calibrate,
        "train": _train,
        "eval": _eval,
        "rank": _rank,
        "target": _client,
        "pattern": _client,
        "estop": _client,
        "status": _client,
        "watch": _client,
        "view": _client,
        "play": _play,
        "router": _router,
    }
    if args.command in handlers:
        return handlers[args.command](args)
    if args.command == "run" or args.sim:
        return _run(args)
    _parser().print_help()
    return 2


SYSTEM_CONFIG = Path("/etc/dtxd/dtxd.toml")  # what `dtxd service install` writes


def config_path(args: argparse.Namespace) -> Path | None:
    """The config file: --config, else $DTXD_CONFIG, else /etc/dtxd/dtxd.toml if there is one; None: defaults."""
    if args.config is not None:
        return args.config
    if os.environ.get("DTXD_CONFIG"):
        return Path(os.environ["DTXD_CONFIG"])
    return SYSTEM_CONFIG if SYSTEM_CONFIG.is_file() else None


def _load_config(args: argparse.Namespace):
    from dtxd import config

    cfg = config.load(config_path(args))
    if args.log_level is None:  # the command line's level wins over the file's
        set_log_level(cfg.daemon.log_level)
    return cfg


@contextlib.contextmanager
def _warm_up_of(model: object) -> Iterator[None]:
    """Name the checkpoint whose first plan is not finite: DTXNetController plans once when it is made.

    Finite but absurd weights (x 1e30) load, then overflow there; a NonFiniteError escaping to
    the command line can only come from that warm-up (the control task catches those of a tick).
    """
    from dtxd.dtxnet.checkpoint import CheckpointError
    from dtxd.dtxnet.control import NonFiniteError

    try:
        yield
    except NonFiniteError as exc:
        text = f"{model}: the model's first plan is not finite ({exc}); the checkpoint is damaged"
        raise CheckpointError(text) from exc


def _run(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from dtxd import config
    from dtxd.daemon.logs import tag_with_mode
    from dtxd.daemon.service import Daemon
    from dtxd.daemon.signals import StopSignals
    from dtxd.daemon.statusline import Tally, report, summary

    cfg = _load_config(args)
    if getattr(args, "pattern", None):
        cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, pattern=args.pattern))
    seconds = getattr(args, "seconds", None)
    if seconds is not None and not seconds > 0:  # 0 would run until SIGTERM, nan never
        raise ValueError(f"--seconds must be > 0, got {seconds}")
    config.check_record(cfg)  # before anything is armed: a recording that cannot start stops the run
    with _warm_up_of(cfg.daemon.model):
        daemon = Daemon(
            cfg,
            sim=args.sim,
            seed=args.seed,
            override_checkpoint=args.override_checkpoint,
            clock_offset=getattr(args, "clock_offset", 0.0),
        )
    tag_with_mode(daemon)
    every = args.status_every
    if every is None:  # systemd's journal gets the mode changes, a person at a terminal a line every 5 s
        every = 5.0 if sys.stderr.isatty() and "INVOCATION_ID" not in os.environ else 0.0
    tally = Tally()
    daemon.tick_listeners.append(tally)
    signals = StopSignals()  # SIGTERM, SIGHUP, SIGINT and the catchable fatal ones: all stop with torque off

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        signals.install(loop, stop)
        if getattr(args, "seconds", None):
            loop.call_later(args.seconds, stop.set)
        reporting = asyncio.create_task(report(daemon, tally, every, stop)) if every > 0 else None
        why = "error"
        try:
            await daemon.run(stop)
            why = signals.caught.name if signals.caught is not None else f"--seconds {seconds:g}"
        finally:  # on a terminal or not, whatever ended it: the run's closing summary
            logging.getLogger("dtxd").info("%s", summary(daemon, tally, why))
        if reporting is not None:
            await reporting

    asyncio.run(main())
    return signals.exit_code


def _eval(args: argparse.Namespace) -> int:
    from dtxd import assets
    from dtxd.experiments.eval_report import TARGETS
    from dtxd.experiments.evaluate import CONTROLLERS, evaluate
    from dtxd.experiments.score_targets import is_score

    controllers = list(CONTROLLERS) if args.controllers == "all" else args.controllers.split(",")
    if args.controllers == "all" and not args.lockstep:
        controllers.remove("oracle")  # it plans on the world itself: lockstep only
    targets = args.targets.split(",")
    bad = [c for c in controllers if c not in CONTROLLERS]
    bad += [t for t in targets if t not in TARGETS and not is_score(t)]
    if bad:
        raise ValueError(f"unknown controller or target generation: {', '.join(bad)}")
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    from dtxd.experiments.oracle import OracleConfig

    seeds = list(range(args.seed, args.seed + args.seeds))
    oracle = OracleConfig(samples=args.oracle_samples, seed=args.seed)
    cfg = _load_config(args)
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1) if args.lockstep else 1
    models = args.models or assets.models()  # the shipped checkpoints, wherever dtxd is installed
    evaluate(
        cfg,
        controllers,
        targets,
        args.minutes,
        seeds,
        args.out,
        models,
        oracle,
        args.lockstep,
        jobs,
        args.rerun,
        args.vary,
        args.volume,
    )
    print((args.out / "results.md").read_text())
    return 0


def _rank(args: argparse.Namespace) -> int:
    import json

    from dtxd.experiments.ranking import rank, table

    if args.seeds < 1 or args.states < 1:
        raise ValueError(f"--seeds and --states must be >= 1, got {args.seeds} and {args.states}")
    jobs = args.jobs if args.jobs is not None else os.cpu_count() or 1
    seeds = list(range(args.seed, args.seed + args.seeds))
    doc = rank(_load_config(args), [str(c) for c in args.checkpoints], seeds, args.states, jobs)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    print(table(doc))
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
    if args.command == "status" and args.all:
        if args.robot:
            raise ValueError("status --all lists every robot: give it no --robot")
        for line in client.status_lines(client.status_all(zcfg)):
            print(line)
        return 0
    key, doc = {
        "target": lambda: _target(args),
        "pattern": lambda: ("cmd/pattern", {"pattern": args.name, "seed": args.seed}),
        "estop": lambda: ("cmd/estop", {"estop": not args.clear}),
        "status": lambda: ("status", None),
    }[args.command]()
    print(json.dumps(client.request(zcfg, args.robot, key, doc), indent=2))
    return 0


def _play(args: argparse.Namespace) -> int:
    from dtxd.clients import play

    opts = play.Options(
        args.file,
        tuple(args.robot),
        tuple(args.part),
        args.loop,
        args.tempo,
        args.start,
        args.volume,
        args.lead,
        args.skip_unplayable,
    )
    return play.main(_load_config(args).zenoh, opts)


def _router(args: argparse.Namespace) -> int:
    from dtxd import router

    config = getattr(args, "config", None)
    if config is not None and config.suffix == ".toml":
        raise ValueError(f"dtxd router --config takes a zenohd JSON5 file, not a TOML config: {config}")
    return router.run(args.listen, str(config) if config is not None else None)


def _target(args: argparse.Namespace) -> tuple[str, dict]:
    """`dtxd target`: cmd/target for one hit, or cmd/clear with --clear (every client's hits, or --sender's)."""
    sender = {"sender": args.sender} if args.sender is not None else {}
    if args.clear:
        if args.volume is not None:
            raise ValueError("--clear removes hits: give it no --volume")
        return "cmd/clear", sender
    if args.volume is None:
        raise ValueError("give --volume V with --in S or --at T (or --clear)")
    when = {"in": args.in_} if args.in_ is not None else {"at": args.at}
    return "cmd/target", {"volume": args.volume, **when, **sender}


def _demo(args: argparse.Namespace) -> int:
    from dtxd.experiments import demo

    return demo.main(args.out, args.seed)


def _collect(args: argparse.Namespace) -> int:
    from dtxd import progress
    from dtxd.offline.collect import ORACLE, ControlRun, collect
    from dtxd.view.recording import rrd_path

    cfg = _load_config(args)
    if args.steps is not None and args.steps < 1:  # 0 would silently mean [collect] steps
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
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
    with progress.ticks("collect") as show, _warm_up_of(args.controller):
        collect(cfg, out, args.sim, args.steps, show, args.lockstep, rerun, control, args.vary)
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
    for key in ("epochs", "seed", "history"):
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
    from dtxd.drivers.base import DeviceNotFound
    from dtxd.drivers.xm430_port import SCAN_BAUDRATES, list_serial_ports, scan

    ports = args.port or list_serial_ports()
    if not ports:
        raise DeviceNotFound("no serial ports found (is the U2D2 plugged in? pass --port for a pty)")
    print(f"scanning {', '.join(ports)} ...", file=sys.stderr)
    results = scan(ports, tuple(args.baud) or SCAN_BAUDRATES, skip_unopenable=not args.port)
    for r in results:
        servos = ", ".join(f"ID {i} (model {m})" for i, m in sorted(r.servos.items()))
        print(f"{r.port} at {r.baudrate} bit/s: {servos}")
    if not results:  # nothing to use: as a missing device, not a bug (exit 1)
        bauds = ", ".join(map(str, tuple(args.baud) or SCAN_BAUDRATES))
        raise DeviceNotFound(f"no servos answered on {', '.join(ports)} at {bauds} bit/s (servo supply on?)")
    return 0


def _servo(args: argparse.Namespace) -> int:
    from dtxd import bringup

    cfg = _load_config(args)
    xm430 = cfg.xm430
    if args.servo_action == "setup":
        return bringup.setup_command(xm430, args.port, args.ids, args.baudrate, args.scan_baud)
    if args.servo_action == "range":
        from dtxd.bringup_range import range_command

        return range_command(cfg, config_path(args), args.margin, args.seconds)
    if args.servo_action == "jog":
        from dtxd.bringup_jog import jog_command

        return jog_command(xm430, args.torque, args.seconds, args.yes)
    return bringup.zero_command(xm430, args.config)


def _mics(args: argparse.Namespace) -> int:
    from dtxd.bringup_mics import mics_command

    return mics_command(_load_config(args).mic)


def _cameras(args: argparse.Namespace) -> int:
    from dtxd.drivers.base import DeviceNotFound
    from dtxd.drivers.cameras import list_cameras

    cameras = list_cameras()
    if not cameras:
        raise DeviceNotFound("no RealSense camera found (is it plugged into a USB 3 port? `lsusb | grep 8086`)")
    for camera in cameras:
        print(camera.line())
    return 0


def _camera(args: argparse.Namespace) -> int:
    from dtxd.control import background
    from dtxd.drivers.base import DriverError

    cfg = _load_config(args)
    if not 1 <= args.frames <= 300:
        raise ValueError(f"--frames must be 1..300, got {args.frames}")
    if not args.yes:
        print(
            "Take the arm out of the camera's view (lift it off, or swing it aside and hold it there);\n"
            "leave the drum, the light and the camera as they will be when it plays. Enter when ready.",
            file=sys.stderr,
        )
        input()
    print(f"taking {args.frames} frames ...", file=sys.stderr)
    image, quality, serial = background.capture(cfg.d435, args.frames)
    problems = quality.problems(cfg.d435)
    if problems:
        raise DriverError("the picture is not a usable background, nothing stored: " + "; ".join(problems))
    path = background.background_path(cfg)
    background.store(path, image, quality, serial)
    print(f"background of {serial}: {quality.width}x{quality.height}, mean grey {quality.mean:.0f}, -> {path}")
    print("the daemon and dtxd collect read it from there; put the arm back before starting them")
    return 0


def _twin(args: argparse.Namespace) -> int:
    from dtxd.sim import robot

    return robot.main(args.twin_args)


def _service(args: argparse.Namespace) -> int:
    from dtxd import install

    config = str(args.config.resolve()) if args.config else "/" + install.CONFIG  # --config: the unit's config file
    svc = install.Service(user=args.user, config=config, adapter_serial=args.adapter_serial)
    if args.print_only:
        for rel, text in install.files(svc).items():
            print(f"# /{rel}\n{text}")
        return 0
    act = install.install if args.action == "install" else install.uninstall
    for line in act(svc, args.root):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
