"""dtxd's configuration: one TOML file, one section per component, every key checked.

Each section maps onto the config dataclass that sits beside its component (`[xm430]` ->
`drivers.xm430.XM430Config`, `[train]` -> `dtxd.dtxnet.config.TrainConfig`, ...). A key that does
not exist, a value of the wrong type or out of range stops loading with a ConfigError that
names the file, the section and the key. `systemd/dtxd.toml` lists every key with its default.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import stat
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import tomlkit

from dtxd import assets
from dtxd.drivers.d435_config import D435Config
from dtxd.drivers.mic import MicConfig
from dtxd.drivers.xm430 import XM430Config
from dtxd.dtxnet.config import BabbleConfig, ControlConfig, PlannerConfig, TrainConfig, soft_limits_problem
from dtxd.perception.image import ImageConfig
from dtxd.perception.sound import DRUM_BAND
from dtxd.perception.task import SoundCalibration
from dtxd.settings import RANGES, ConfigError, check_robot_id, checked, short_repr

MIN_WINDOW, MAX_WINDOW = 256, 480_000  # samples: 5 ms at 48 kHz .. the longest ring buffer


@dataclass(frozen=True)
class RobotConfig:
    """Who this robot is."""

    id: str = "wadaiko"  # the <robot> in the Zenoh keys dtxd/<robot>/..., [a-z0-9_-]{1,64}

    def __post_init__(self) -> None:
        check_robot_id(self.id, "[robot] id")


@dataclass(frozen=True)
class SoundConfig:
    """Task state from sound: the band and the calibration made by `dtxd calibrate`."""

    window: int = 3200  # samples of the FFT window that ends at each tick (1/15 s at 48 kHz)
    v_thre: float | None = None  # band peak that counts as a hit; None: not calibrated yet
    v_ref: float | None = None  # band peak that reads as o = 1
    # s a lockstep run's window ends before the tick: the real-time path hears the drum this much
    # later than the world strikes it (the twin rig's physics chunks, the mic's ADC slots,
    # PortAudio); the measurement behind the value is in docs/dataset.md.
    lockstep_delay: float = 0.015

    def __post_init__(self) -> None:
        # A shorter window has no FFT bin in the drum band at most rates; 0 would read as a sensor
        # that never delivers ("not 0 audio samples") instead of as a bad key.
        if isinstance(self.window, bool) or not MIN_WINDOW <= self.window <= MAX_WINDOW:
            raise ValueError(
                f"[sound] window = {short_repr(self.window)} samples must be in {MIN_WINDOW}..{MAX_WINDOW} "
                "(3200 is 1/15 s at 48 kHz)"
            )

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
        for key in ("steps", "raw_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"collect.{key} must be >= 1, got {short_repr(getattr(self, key))}")
        lo, hi, _ = RANGES["collect.rate"]
        if isinstance(self.rate, bool) or not lo <= self.rate <= hi:  # also refuses nan
            raise ValueError(f"collect.rate must be a number of Hz in [{lo:g}, {hi:g}], got {short_repr(self.rate)}")
        if not 0 <= self.camera_workers <= 16:
            raise ValueError(f"collect.camera_workers must be in 0..16, got {self.camera_workers}")


@dataclass(frozen=True)
class DaemonConfig:
    """What the daemon runs and how it judges its sensors."""

    # DTXNET checkpoint; the default is the shipped 1- (in the package), under [planner] ready
    model: str = field(default_factory=lambda: str(assets.path(assets.DEFAULT_MODEL)))
    pattern: str = "auto"  # target generator at start: constant, random, off; auto: constant with --sim, else off
    stale_joints: float = 0.25  # s: older servo data puts the daemon in safe mode
    stale_frame: float = 0.3  # s: older camera frame, idem
    stale_audio: float = 0.25  # s: older audio window, idem
    record: str = ""  # folder to record each run into as a dataset; empty: no recording
    threads: int = 1  # torch threads of the optimisation (the loop and the drivers need the other core)
    state_dir: str = ""  # where the e-stop survives restarts; empty: $STATE_DIRECTORY, else ~/.local/state/dtxd
    log_level: str = "info"  # debug, info, warning or error; --log-level overrides it
    bus_wait: float = 0.0  # s the daemon waits at start for the servo port and its servos; 0: until they come
    rt_priority: int = 0  # SCHED_FIFO priority of the control thread and the servo bus thread; 0: off (realtime.py)

    def __post_init__(self) -> None:
        if not self.bus_wait >= 0:  # also refuses nan
            raise ValueError(f"daemon.bus_wait must be >= 0 s (0: no limit), got {self.bus_wait}")
        if self.log_level not in ("debug", "info", "warning", "error"):
            got = short_repr(self.log_level)
            raise ValueError(f"daemon.log_level must be debug, info, warning or error, got {got}")
        for key in ("stale_joints", "stale_frame", "stale_audio"):
            if not getattr(self, key) > 0:  # also refuses nan
                raise ValueError(f"daemon.{key} must be > 0 s, got {getattr(self, key)}")
        if self.threads < 1:
            raise ValueError(f"daemon.threads must be >= 1, got {short_repr(self.threads)}")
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


def _band_has_bin(window: int, rate: int) -> bool:
    """Whether an rfft of `window` samples at `rate` Hz has a bin in the drum band (as band_peak needs)."""
    lo, hi = DRUM_BAND
    return math.ceil(lo * window / rate) <= math.floor(hi * window / rate)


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
    if problem := soft_limits_problem(b.theta_min, b.theta_max, "babble"):
        raise ValueError(problem)
    if cfg.control.u_min >= cfg.control.u_max or cfg.babble.u_min >= cfg.babble.u_max:
        raise ValueError("u_min must be below u_max in [control] and [babble]")
    if cfg.planner.ready_pose and len(cfg.planner.ready_pose) != motors:
        raise ValueError(f"planner.ready_pose needs one angle per servo of xm430.ids ({motors}), or none")
    for i, angle in enumerate(cfg.planner.ready_pose):
        if not b.theta_min[i] <= angle <= b.theta_max[i]:
            raise ValueError(
                f"planner.ready_pose[{i}] = {angle:g} rad is outside the soft limits"
                f" [babble.theta_min[{i}], babble.theta_max[{i}]] = [{b.theta_min[i]:g}, {b.theta_max[i]:g}] rad"
            )
    _check_window(cfg.sound, cfg.mic)


def _check_window(sound: SoundConfig, mic: MicConfig) -> None:
    """The sound window must fit the mic's ring buffer and hold an FFT bin in the drum band."""
    window, rate = sound.window, mic.sample_rate
    if window > mic.ring_seconds * rate:
        raise ValueError(
            f"[sound] window = {window} samples is longer than the mic's ring buffer "
            f"([mic] ring_seconds x sample_rate = {mic.ring_seconds * rate:g} samples)"
        )
    if not _band_has_bin(window, rate):
        raise ValueError(
            f"[sound] window = {window} samples at [mic] sample_rate = {rate} Hz has no FFT bin in the drum band "
            f"{DRUM_BAND[0]:g}-{DRUM_BAND[1]:g} Hz; make it longer"
        )


def section(source: str, name: str, table: object, label: str | None = None) -> object:
    """Section `name` of Config (its dataclass) from a mapping saved elsewhere (a checkpoint), checked as at load."""
    cls = type(getattr(Config(), name))
    return checked(source, name, cls, table, label)


def _read(path: Path) -> str:
    """The text of a config file, or a ConfigError that names it."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"no config file at {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a directory, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the config file: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a TOML text file (byte {exc.start} is not UTF-8)") from None


# The keys that name files or folders. A relative one in a config file is relative to that file's
# folder, not to wherever dtxd was started (a unit's working directory, a shell's).
TWIN_CAMERA = "twin:"  # a [d435] serial naming a twin robot's camera socket (sim/rs_link.py), a path too
PATH_KEYS = {
    "daemon": ("model", "record", "state_dir"),
    "d435": ("background",),
    "zenoh": ("config_file",),
    "collect": ("out",),
}


def _resolved(data: dict, folder: Path) -> dict:
    """The file's tables with each relative path key made absolute against `folder`."""
    for section, keys in PATH_KEYS.items():
        table = data.get(section)
        for key in keys if isinstance(table, dict) else ():
            value = table.get(key)
            if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
                table[key] = str((folder / value).absolute())
    camera = data.get("d435")
    serial = camera.get("serial") if isinstance(camera, dict) else None
    if isinstance(serial, str) and serial.startswith(TWIN_CAMERA):
        socket = Path(serial[len(TWIN_CAMERA) :])
        if not socket.is_absolute():  # a twin's socket, beside the config as every path key
            camera["serial"] = TWIN_CAMERA + str((folder / socket).absolute())
    return data


def load(path: Path | None = None) -> Config:
    """The configuration from a TOML file (defaults for what it leaves out), or the defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(_read(path))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    sections = {f.name: f for f in dataclasses.fields(Config)}
    kwargs = {}
    for name, table in _resolved(data, path.parent).items():
        if name not in sections:
            raise ConfigError(f"{path}: unknown section [{name}]; known: {', '.join(sections)}")
        kwargs[name] = checked(str(path), name, type(getattr(Config(), name)), table)
    try:
        return Config(**kwargs)
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def state_dir(cfg: Config) -> Path:
    """Where the daemon keeps what must survive a restart (the e-stop, the camera's background).

    [daemon] state_dir, else systemd's $STATE_DIRECTORY (StateDirectory=dtxd: /var/lib/dtxd), else
    $XDG_STATE_HOME/dtxd (~/.local/state/dtxd).
    """
    if cfg.daemon.state_dir:
        return Path(cfg.daemon.state_dir)
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    return Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "dtxd"


def check_writable(folder: str | Path, key: str) -> Path:
    """The folder, made if need be, or a ConfigError naming `key` if it cannot be made or written in.

    Called before the daemon arms: a recording that fails at its first flush would otherwise stop
    the run after torque was already switched on.
    """
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ConfigError(f"{key} = {str(folder)!r}: cannot write there: {exc.strerror or exc}") from None
    return path


def check_record(cfg: Config) -> None:
    """ConfigError naming [daemon] record unless its folder can be written (no folder: no recording)."""
    if cfg.daemon.record:
        check_writable(cfg.daemon.record, "[daemon] record")


def store_calibration(path: Path, calibration: SoundCalibration) -> None:
    """Write v_thre and v_ref into [sound] of the TOML file, keeping its comments.

    The file is checked before anything is written, then replaced in one rename, so a failure
    leaves it as it was; the ConfigError names the file and carries the values to enter by hand.
    """
    path = Path(path)
    values = f"v_thre = {calibration.v_thre:.6g}, v_ref = {calibration.v_ref:.6g} were not stored"
    doc = _calibration_doc(path, values)
    doc["sound"]["v_thre"] = float(calibration.v_thre)
    doc["sound"]["v_ref"] = float(calibration.v_ref)
    try:
        _replace(path, tomlkit.dumps(doc))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write the config file: {exc.strerror or exc}; {values}") from None


def _calibration_doc(path: Path, values: str) -> tomlkit.TOMLDocument:
    """The file's TOML document with a [sound] table, or a ConfigError naming the file."""
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{path}: the config file is read-only; {values}")
    try:
        doc = tomlkit.parse(_read(path)) if path.exists() else tomlkit.document()
    except tomlkit.exceptions.ParseError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}; {values}") from None
    except ConfigError as exc:
        raise ConfigError(f"{exc}; {values}") from None
    if "sound" not in doc:
        doc["sound"] = tomlkit.table()
    if not isinstance(doc["sound"], dict):
        raise ConfigError(f"{path}: sound = {short_repr(doc['sound'])} is not a table: fix [sound] first; {values}")
    return doc


def _replace(path: Path, text: str) -> None:
    """Write `text` to a file beside `path` and rename it over `path`, keeping its mode and owner."""
    old = path.stat() if path.exists() else None
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        if old is not None:
            os.chmod(tmp, stat.S_IMODE(old.st_mode))
            with contextlib.suppress(PermissionError):  # only root can give a file away
                os.chown(tmp, old.st_uid, old.st_gid)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
