"""`dtxd servo setup` and `dtxd servo zero`: the servo bring-up commands, and storing the zero in the config.

The bus work is `drivers.xm430_setup`; this module turns the config and the command's options
into its arguments, prints what it did, and writes `[xm430] zero_position` into the config
file with tomlkit, so that the file's comments and layout stay as they were.
"""

from __future__ import annotations

import os
import stat
import sys
import tempfile
import typing
from collections.abc import Sequence
from pathlib import Path

import tomlkit

from drivers.xm430 import XM430Config
from drivers.xm430_port import SCAN_BAUDRATES
from drivers.xm430_setup import ZERO_READING, check_baudrate, setup, zero
from dtxd.config import ConfigError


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
    results = setup(port, target_ids, target_baud, cfg.return_delay_time, rates, retries=max(cfg.retries, 2))
    for r in results:
        print(r.line())
    if not any(r.changes for r in results):
        print(f"nothing changed: the servos on {port} were set up already")
    return 0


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
    _check_writable(path, values)
    try:
        doc = tomlkit.parse(path.read_text(encoding="utf-8")) if path.exists() else tomlkit.document()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the config file: {exc}; {values}") from None
    except tomlkit.exceptions.ParseError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}; {values}") from None
    if "xm430" not in doc:
        doc["xm430"] = tomlkit.table()
    if not isinstance(doc["xm430"], dict):
        raise ConfigError(f"{path}: xm430 is not a table: fix [xm430] first; {values}")
    doc["xm430"]["zero_position"] = value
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
