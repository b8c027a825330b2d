"""`dtxd servo setup` and `dtxd servo zero`: the servo bring-up commands, and storing their results in the config.

The bus work is `drivers.xm430_setup`; this module turns the config and the command's options
into its arguments, prints what it did, and writes `[xm430] zero_position` into the config
file with tomlkit, so that the file's comments and layout stay as they were (`store_keys`).
`limp_bus` is the bus with torque off that `dtxd servo range` and `dtxd servo jog`
(`dtxd.bringup_range`, `dtxd.bringup_jog`) work on.
"""

from __future__ import annotations

import contextlib
import math
import os
import stat
import sys
import tempfile
import typing
from collections.abc import Iterator, Sequence
from pathlib import Path

import tomlkit

from dtxd.config import ConfigError
from dtxd.drivers.base import DeviceNotFound, DriverError
from dtxd.drivers.xm430 import XM430Config
from dtxd.drivers.xm430_port import SCAN_BAUDRATES
from dtxd.drivers.xm430_setup import ZERO_READING, SetupBus, check_baudrate, setup, zero
from dtxd.drivers.xm430_table import ADDR_TORQUE_ENABLE, PULSES_PER_REV

JOINTS = ("shoulder", "elbow")  # the joints of [xm430] ids, in order
# Servos that share an ID (factory-new XM430s are all ID 1, 57600 bit/s) answer at once: their
# replies collide, and a broadcast ping finds none of them.
SHARED_ID_HINT = (
    "servos that share an ID (factory-new ones are all ID 1) garble each other's replies: connect one"
    " servo at a time and run `dtxd servo setup --ids N` for each (docs/hardware.md, Bring-up)"
)


def parse_ids(text: str) -> tuple[int, ...]:
    """--ids "1,2" as (1, 2); ValueError naming the option."""
    try:
        ids = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--ids must be servo IDs separated by commas (e.g. 1,2), got {text!r}") from None
    try:
        XM430Config(ids=ids)  # distinct, 0..252
    except ValueError as exc:
        raise ValueError(f"--ids: {exc}") from None
    return ids


def setup_command(
    cfg: XM430Config,
    port: str | None = None,
    ids: str | None = None,
    baudrate: int | None = None,
    scan_baudrates: Sequence[int] = (),
) -> int:
    """`dtxd servo setup`: one line per servo on stdout; 0, or an error raised for the command line."""
    port = port or cfg.port
    target_ids = parse_ids(ids) if ids is not None else cfg.ids
    target_baud = check_baudrate(cfg.baudrate if baudrate is None else baudrate)
    rates = tuple(scan_baudrates) or SCAN_BAUDRATES
    print(f"looking for servos on {port} at {', '.join(map(str, rates))} bit/s ...", file=sys.stderr)
    try:
        results = setup(port, target_ids, target_baud, cfg.return_delay_time, rates, retries=max(cfg.retries, 2))
    except DeviceNotFound as exc:
        if len(target_ids) > 1 and str(exc).startswith("no servo answered"):
            raise DeviceNotFound(f"{exc}; {SHARED_ID_HINT}") from None
        raise
    for r in results:
        print(r.line())
    if not any(r.changes for r in results):
        print(f"nothing changed: the servos on {port} were set up already")
    return 0


def joint_name(index: int) -> str:
    """Joint `index` (from 0, in the order of [xm430] ids) in words: "joint 1 (shoulder)"."""
    return f"joint {index + 1}" + (f" ({JOINTS[index]})" if index < len(JOINTS) else "")


def angle_of(cfg: XM430Config, position: int) -> float:
    """A Present Position in rad, as the driver reads it ([xm430] zero_position is 0 rad)."""
    return (position - cfg.zero_position) * (2.0 * math.pi / PULSES_PER_REV)


@contextlib.contextmanager
def limp_bus(cfg: XM430Config) -> Iterator[SetupBus]:
    """The servo bus, locked, with every servo of `cfg.ids` answering and its torque off; torque off again at the end.

    DeviceNotFound names the servos that do not answer (run `dtxd servo setup`). Whatever ends
    the block (an error, Ctrl-C), every servo's torque is turned off before the port is let go.
    """
    bus = SetupBus(cfg.port, cfg.baudrate, max(cfg.retries, 2))
    bus.open()
    try:
        missing = [i for i in cfg.ids if bus.ping(i) is None]
        if missing:
            raise DeviceNotFound(
                f"servo{'s' * (len(missing) > 1)} {', '.join(map(str, missing))} not answering on {cfg.port} at"
                f" {cfg.baudrate} bit/s: run `dtxd servo setup` (or `dtxd scan` to see what is there)"
            )
        for dxl_id in cfg.ids:
            bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
        yield bus
    finally:
        try:
            for dxl_id in cfg.ids:
                with contextlib.suppress(DriverError):  # each one tried, whatever the others do
                    bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
        finally:
            bus.close()


def zero_command(cfg: XM430Config, path: Path | None) -> int:
    """`dtxd servo zero`: the held pose as every joint's 0 rad, into the servos and the config file."""
    if path is None:
        raise ValueError("give --config FILE: the zero position is stored in a config file")
    path = Path(path)
    _check_writable(path, "nothing was changed")
    print(
        f"reading the joints of servos {', '.join(map(str, cfg.ids))} on {cfg.port} (torque off) ...", file=sys.stderr
    )
    results = zero(cfg.port, cfg.baudrate, cfg.ids, retries=max(cfg.retries, 2))
    for r in results:
        print(r.line())
    store_zero(path, [ZERO_READING] * len(results))
    print(f"zero_position = {ZERO_READING} -> [xm430] of {path}")
    return 0


def _per_servo() -> bool:
    """Whether XM430Config.zero_position takes one value per servo (a tuple) or one for all."""
    hint = typing.get_type_hints(XM430Config)["zero_position"]
    return tuple in (typing.get_origin(hint), *(typing.get_origin(a) or a for a in typing.get_args(hint)))


def store_zero(path: Path, zeros: Sequence[int]) -> None:
    """Write [xm430] zero_position (one Present Position per servo) into the TOML file, keeping its comments.

    The key takes the form XM430Config gives it: one value for all servos (then `zeros` must
    agree) or a list. The file is checked before anything is written, then replaced in one
    rename, so a failure leaves it as it was; the ConfigError names the file and the values.
    """
    path = Path(path)
    zeros = [int(z) for z in zeros]
    values = f"zero_position = {zeros} was not stored"
    if not zeros:
        raise ValueError("no zero positions to store")
    if _per_servo():
        value = tomlkit.array(zeros)
    elif len(set(zeros)) == 1:
        value = zeros[0]
    else:
        raise ValueError(f"[xm430] zero_position is one value for all servos; {values} (they differ)")
    XM430Config(zero_position=value if isinstance(value, int) else tuple(zeros))  # its range check, before writing
    store_keys(path, "xm430", {"zero_position": value}, values)


def store_keys(path: Path, section: str, keys: dict[str, object], values: str) -> None:
    """Set `keys` in [section] of the TOML file, keeping its comments and everything else in it.

    The file is checked before anything is written, then replaced in one rename, so a failure
    leaves it as it was; the ConfigError names the file and ends with `values` (what was not stored).
    """
    path = Path(path)
    _check_writable(path, values)
    try:
        doc = tomlkit.parse(path.read_text(encoding="utf-8")) if path.exists() else tomlkit.document()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the config file: {exc}; {values}") from None
    except tomlkit.exceptions.ParseError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}; {values}") from None
    if section not in doc:
        doc[section] = tomlkit.table()
    if not isinstance(doc[section], dict):
        raise ConfigError(f"{path}: {section} is not a table: fix [{section}] first; {values}")
    for key, value in keys.items():
        doc[section][key] = value
    try:
        _replace(path, tomlkit.dumps(doc))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write the config file: {exc.strerror or exc}; {values}") from None


def _check_writable(path: Path, values: str) -> None:
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{path}: the config file is read-only; {values}")
    if not path.parent.is_dir():
        raise ConfigError(f"{path}: no folder {path.parent} for the config file; {values}")


def _replace(path: Path, text: str) -> None:
    """Write `text` to a file beside `path` and rename it over `path`, keeping its permissions."""
    mode = stat.S_IMODE(path.stat().st_mode) if path.exists() else None
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
