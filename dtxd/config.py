"""dtxd's configuration: one TOML file, one section per component, every key checked.

Each section maps onto the config dataclass that sits beside its component (`[xm430]` ->
`drivers.xm430.XM430Config`, `[train]` -> `dtxd.dtxnet.config.TrainConfig`, ...). A key that does
not exist, a value of the wrong type or out of range stops loading with a ConfigError that
names the file, the section and the key. `systemd/dtxd.toml` lists every key with its default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import tomlkit

from drivers.d435_config import D435Config
from drivers.mic import MicConfig
from drivers.xm430 import TORQUE_CEILING, XM430Config
from dtxd.dtxnet.config import BabbleConfig, ControlConfig, PlannerConfig, TrainConfig
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file, section and key."""


_TQ = (-TORQUE_CEILING, TORQUE_CEILING, "N m")
# The range of every float key (both ends included), README "Configuration". A key of a tuple
# applies to each item; "key[i]" to one position. Nothing non-finite is ever accepted.
RANGES: dict[str, tuple[float, float, str]] = {
    "xm430.torque_constant": (0.1, 10.0, "N m/A"),
    "xm430.current_unit": (1e-4, 1e-2, "A"),
    "xm430.torque_limit": (0.01, TORQUE_CEILING, "N m"),
    "d435.stop_timeout": (0.05, 30.0, "s"),
    "mic.ring_seconds": (0.5, 60.0, "s"),
    "mic.latency": (0.0, 1.0, "s"),
    "mic.gap_tolerance": (0.001, 1.0, "s"),
    "mic.gap_confirm": (0.01, 10.0, "s"),
    "image.flow_scale": (0.1, 100.0, ""),
    "image.farneback[0]": (0.1, 0.9, "pyramid scale"),
    "image.farneback[5]": (0.5, 3.0, "poly sigma"),
    "sound.v_thre": (1e-12, 1e12, "band peak"),
    "sound.v_ref": (1e-12, 1e12, "band peak"),
    "sound.lockstep_delay": (0.0, 0.2, "s"),
    "babble.du_max": (0.001, TORQUE_CEILING, "N m"),
    "babble.u_min": _TQ,
    "babble.u_max": _TQ,
    "babble.theta_min": (-math.pi, math.pi, "rad"),
    "babble.theta_max": (-math.pi, math.pi, "rad"),
    "collect.rate": (1.0, 100.0, "Hz"),
    "train.w_j": (0.0, 1e4, ""),
    "train.w_i": (0.0, 1e4, ""),
    "train.w_o": (0.0, 1e4, ""),
    "train.alpha": (1.0, 1e3, ""),
    "train.train_fraction": (0.05, 0.95, ""),
    "train.lr": (1e-7, 1.0, ""),
    "control.gamma_max": (0.0, 2 * TORQUE_CEILING, "N m"),
    "control.u_min": _TQ,
    "control.u_max": _TQ,
    "control.alpha": (1.0, 1e3, ""),
    "planner.ready_kp": (0.0, 10.0, "N m/rad"),
    "planner.ready_kd": (0.0, 1.0, "N m s/rad"),
    "planner.quiet": (0.0, 1e3, ""),
    "planner.ready_pose": (-math.pi, math.pi, "rad"),
    "daemon.stale_joints": (0.01, 1.0, "s"),
    "daemon.stale_frame": (0.01, 1.0, "s"),
    "daemon.stale_audio": (0.01, 1.0, "s"),
    "view.rate": (0.0, 30.0, "Hz"),
}


@dataclass(frozen=True)
class RobotConfig:
    """Who this robot is."""

    id: str = "wadaiko"  # the <robot> in the Zenoh keys dtxd/<robot>/...


@dataclass(frozen=True)
class SoundConfig:
    """Task state from sound: the band and the calibration made by `dtxd calibrate`."""

    window: int = 3200  # samples of the FFT window that ends at each tick (1/15 s at 48 kHz)
    v_thre: float | None = None  # band peak that counts as a hit; None: not calibrated yet
    v_ref: float | None = None  # band peak that reads as o = 1
    # s a lockstep run's window ends before the tick: the real-time path hears the drum this much
    # later than the world strikes it (the twin rig's physics chunks, the mic's ADC slots,
    # PortAudio). Measured on the twins: a strike reaches the onset tick 61 ms later in real time
    # against 45 ms in lockstep, 60 ms with this delay (README "Data collection").
    lockstep_delay: float = 0.015

    def calibration(self) -> SoundCalibration | None:
        """The calibration, or None before `dtxd calibrate` has run."""
        if self.v_thre is None or self.v_ref is None:
            return None
        return SoundCalibration(self.v_thre, self.v_ref)


@dataclass(frozen=True)
class CollectConfig:
    """Random-torque data collection (`dtxd collect`)."""

    steps: int = 4500  # 5 min at 15 Hz, the paper's dataset
    rate: float = 15.0  # Hz, control rate
    raw_every: int = 75  # keep every k-th raw camera frame (5 s at 15 Hz), for debugging
    seed: int = 0  # seed of the random walk and of the twin's noise
    out: str = "data"  # folder for new datasets
    camera_workers: int = 2  # processes that render a lockstep collection's camera; 0: in the control loop

    def __post_init__(self) -> None:
        if self.steps < 1 or self.rate <= 0 or self.raw_every < 1:
            raise ValueError("steps and raw_every must be >= 1 and rate > 0")
        if not 0 <= self.camera_workers <= 16:
            raise ValueError(f"collect.camera_workers must be in 0..16, got {self.camera_workers}")


@dataclass(frozen=True)
class DaemonConfig:
    """What the daemon runs and how it judges its sensors."""

    model: str = "models/default/dtxnet-1-.pt"  # DTXNET checkpoint; with [planner] ready, the default controller
    pattern: str = "auto"  # target generator at start: constant, random, off; auto: constant with --sim, else off
    stale_joints: float = 0.25  # s: older servo data puts the daemon in safe mode
    stale_frame: float = 0.3  # s: older camera frame, idem
    stale_audio: float = 0.25  # s: older audio window, idem
    record: str = ""  # folder to record each run into as a dataset; empty: no recording
    threads: int = 1  # torch threads of the optimisation (the loop and the drivers need the other core)
    state_dir: str = ""  # where the e-stop survives restarts; empty: $STATE_DIRECTORY, else ~/.local/state/dtxd

    def __post_init__(self) -> None:
        if min(self.stale_joints, self.stale_frame, self.stale_audio) <= 0 or self.threads < 1:
            raise ValueError("staleness bounds must be > 0 s and threads >= 1")
        if self.pattern not in ("auto", "constant", "random", "off"):
            raise ValueError(f"pattern must be auto, constant, random or off, got {self.pattern!r}")


@dataclass(frozen=True)
class ZenohConfig:
    """The daemon's Zenoh session (and, in client mode, the CLI's)."""

    mode: str = "peer"  # peer: no router needed
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)  # loopback only; a peer's default is every interface
    connect: tuple[str, ...] = ()  # routers or peers to join
    multicast_scouting: bool = False  # off: nothing is announced on the network
    config_file: str = ""  # a Zenoh JSON5 file (TLS, user/password, access control); keys above override it

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh mode must be peer, client or router, got {self.mode!r}")


@dataclass(frozen=True)
class ViewConfig:
    """What the daemon publishes on the `view/...` keys for `dtxd view`, capped for a remote link."""

    rate: float = 15.0  # Hz, at most this many frames a second on each view key; 0: none
    width: int = 320  # px, width of the camera JPEG (a 640x480 frame is scaled down, aspect kept)
    quality: int = 70  # JPEG quality, 1..100
    dtxnet: bool = True  # publish the silhouette and flow too (view/dtxnet)

    def __post_init__(self) -> None:
        if not 16 <= self.width <= 1920:
            raise ValueError(f"view.width must be in 16..1920 px, got {self.width}")
        if not 1 <= self.quality <= 100:
            raise ValueError(f"view.quality must be in 1..100, got {self.quality}")


@dataclass(frozen=True)
class Config:
    """The whole configuration."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    xm430: XM430Config = field(default_factory=XM430Config)
    d435: D435Config = field(default_factory=D435Config)
    mic: MicConfig = field(default_factory=MicConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    sound: SoundConfig = field(default_factory=SoundConfig)
    babble: BabbleConfig = field(default_factory=BabbleConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    view: ViewConfig = field(default_factory=ViewConfig)

    def __post_init__(self) -> None:
        cross_check(self)


def _allowed(hint: object) -> tuple[type, ...]:
    """The plain types a field's annotation admits (int, float, str, bool, tuple, None)."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        return tuple(t for a in args for t in _allowed(a))
    if typing.get_origin(hint) is tuple:
        return (tuple,)
    return (hint,) if isinstance(hint, type) else ()


def _items(where: str, hint: object, value: list) -> list[tuple[object, object]]:
    """(hint, value) per item: tuple[X, ...] gives X to each, tuple[X, Y, Z] one hint per position."""
    args = typing.get_args(hint)
    if not args or (len(args) == 2 and args[1] is Ellipsis):
        return [(args[0] if args else object, v) for v in value]
    if len(value) != len(args):
        raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}: {value!r}")
    return list(zip(args, value, strict=True))


def _check_value(where: str, hint: object, default: object, value: object) -> object:
    """The TOML value as the field's type, or a ConfigError naming `where`."""
    allowed = _allowed(hint)
    if tuple in allowed:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list like {list(default)}, got {value!r}")
        return tuple(_check_value(f"{where}[{i}]", h, None, v) for i, (h, v) in enumerate(_items(where, hint, value)))
    if isinstance(value, bool):
        ok = bool in allowed or object in allowed
    elif isinstance(value, int):
        ok = int in allowed or float in allowed or object in allowed
        value = float(value) if ok and int not in allowed and float in allowed else value
    else:
        ok = isinstance(value, allowed) or object in allowed
    if not ok:
        names = " or ".join(t.__name__ for t in allowed if t is not type(None))
        raise ConfigError(f"{where}: expected {names}, got {value!r}")
    return value


def _check_range(where: str, key: str, value: object) -> None:
    """A ConfigError naming `where` unless each float in `value` is finite and in RANGES[key]."""
    items = list(enumerate(value)) if isinstance(value, tuple) else [(None, value)]
    for i, v in items:
        if not isinstance(v, float):
            continue
        at = where if i is None else f"{where}[{i}]"
        if not math.isfinite(v):
            raise ConfigError(f"{at}: must be a finite number, got {v}")
        bounds = RANGES.get(key if i is None else f"{key}[{i}]") or RANGES.get(key)
        if bounds is not None and not bounds[0] <= v <= bounds[1]:
            lo, hi, unit = bounds
            raise ConfigError(f"{at}: must be in [{lo:g}, {hi:g}]{' ' + unit if unit else ''}, got {v:g}")


def cross_check(cfg: Config) -> None:
    """ValueError naming the keys where sections disagree: commands beyond the servos' torque limit."""
    limit = cfg.xm430.torque_limit
    for name in ("control", "babble"):
        sec = getattr(cfg, name)
        for key in ("u_min", "u_max"):
            if abs(getattr(sec, key)) > limit:
                raise ValueError(
                    f"{name}.{key} = {getattr(sec, key):g} N m is beyond xm430.torque_limit = {limit:g} N m"
                )
    if cfg.babble.du_max > limit:
        raise ValueError(f"babble.du_max = {cfg.babble.du_max:g} N m is beyond xm430.torque_limit = {limit:g} N m")
    b, motors = cfg.babble, len(cfg.xm430.ids)
    if len(b.theta_min) != motors or len(b.theta_max) != motors:
        raise ValueError(f"babble.theta_min and theta_max need one value per servo of xm430.ids ({motors})")
    if not all(lo < hi for lo, hi in zip(b.theta_min, b.theta_max, strict=True)):
        raise ValueError(f"babble.theta_min {b.theta_min} must be below babble.theta_max {b.theta_max}")
    if cfg.control.u_min >= cfg.control.u_max or cfg.babble.u_min >= cfg.babble.u_max:
        raise ValueError("u_min must be below u_max in [control] and [babble]")
    if cfg.planner.ready_pose and len(cfg.planner.ready_pose) != motors:
        raise ValueError(f"planner.ready_pose needs one angle per servo of xm430.ids ({motors}), or none")


def _section(source: str, name: str, cls: type, table: object) -> object:
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    defaults = cls()
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        where = f"{source}: {name}.{key}"
        if key not in known:
            raise ConfigError(f"{where}: unknown key; [{name}] has {', '.join(sorted(known))}")
        kwargs[key] = _check_value(where, hints[key], getattr(defaults, key), value)
        _check_range(where, f"{name}.{key}", kwargs[key])
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{source}: [{name}]: {exc}") from exc


def load(path: Path | None = None) -> Config:
    """The configuration from a TOML file (defaults for what it leaves out), or the defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no config file at {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    sections = {f.name: f for f in dataclasses.fields(Config)}
    kwargs = {}
    for name, table in data.items():
        if name not in sections:
            raise ConfigError(f"{path}: unknown section [{name}]; known: {', '.join(sections)}")
        kwargs[name] = _section(str(path), name, type(getattr(Config(), name)), table)
    try:
        return Config(**kwargs)
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def store_calibration(path: Path, calibration: SoundCalibration) -> None:
    """Write v_thre and v_ref into [sound] of the TOML file, keeping its comments."""
    path = Path(path)
    doc = tomlkit.parse(path.read_text()) if path.exists() else tomlkit.document()
    if "sound" not in doc:
        doc["sound"] = tomlkit.table()
    doc["sound"]["v_thre"] = float(calibration.v_thre)
    doc["sound"]["v_ref"] = float(calibration.v_ref)
    path.write_text(tomlkit.dumps(doc))
