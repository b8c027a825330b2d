"""Checking settings tables: a TOML table (or one saved in a checkpoint) into its dataclass, every key checked.

One checker for the config file (dtxd.config) and for what a checkpoint stored (dtxd.dtxnet.checkpoint):
a key that does not exist, a value of the wrong type, out of its range (RANGES, INT_RANGES),
not finite, or empty where empty means nothing, is a ConfigError naming the source and the key.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing

from dtxd.drivers.xm430 import CURRENT_UNIT_RANGE, TORQUE_CEILING, TORQUE_CONSTANT_RANGE


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file, section and key."""


_TQ = (-TORQUE_CEILING, TORQUE_CEILING, "N m")
_SEED = (0, 2**32 - 1, "")  # numpy and torch both take any seed of 32 bits
# The range of every float key (both ends included), docs/config.md "Ranges". A key of a tuple
# applies to each item; "key[i]" to one position. Nothing non-finite is ever accepted.
RANGES: dict[str, tuple[float, float, str]] = {
    "xm430.torque_constant": (*TORQUE_CONSTANT_RANGE, "N m/A"),  # the XM430-W210's 3.0/2.3 +-10 %
    "xm430.current_unit": (*CURRENT_UNIT_RANGE, "A"),  # its 2.69 mA +-1 %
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
    "daemon.bus_wait": (0.0, 86400.0, "s"),
    "view.rate": (0.0, 30.0, "Hz"),
}
# The range of the int keys that need one, as RANGES. Without a bound a 400-digit integer would
# reach the drivers, torch or numpy and fail there without naming the key. Where a section's
# dataclass refuses a value with a message of its own (xm430.watchdog, control.N1 = 1,
# view.width), that check stands instead.
INT_RANGES: dict[str, tuple[int, int, str]] = {
    "xm430.baudrate": (9600, 4_500_000, "bit/s"),
    "xm430.ids": (0, 252, ""),
    "xm430.retries": (0, 10, ""),
    "planner.tolerance": (0, 2, "ticks"),
    "daemon.rt_priority": (0, 99, "(SCHED_FIFO)"),
    "d435.width": (16, 1920, "px"),
    "d435.height": (16, 1080, "px"),
    "d435.fps": (1, 90, "frames/s"),
    "d435.queue_size": (1, 64, "frames"),
    "mic.device": (0, 1023, "(PortAudio index)"),
    "mic.sample_rate": (8000, 192_000, "Hz"),
    "mic.block_size": (16, 48_000, "samples"),
    "mic.channels": (1, 32, ""),
    "image.blur": (1, 31, "px"),
    "image.threshold": (1, 254, ""),
    "image.morph": (1, 31, "px"),
    "image.farneback[1]": (0, 8, "pyramid levels"),
    "image.farneback[2]": (1, 63, "px window"),
    "image.farneback[3]": (1, 50, "iterations"),
    "image.farneback[4]": (3, 11, "poly n"),
    "collect.steps": (1, 10_000_000, "steps"),
    "collect.raw_every": (1, 1_000_000, "steps"),
    "collect.seed": _SEED,
    "train.T_train": (1, 1000, "steps"),
    "train.epochs": (1, 100_000, ""),
    "train.batch_size": (1, 65_536, "windows"),
    "train.seed": _SEED,
    "train.threads": (1, 256, ""),
    "train.history": (1, 64, "ticks"),
    "control.T_control": (2, 1000, "steps"),
    "control.N1": (1, 1000, ""),  # ControlConfig refuses 1 with its own message
    "control.N2": (1, 1000, ""),
    "daemon.threads": (1, 256, ""),
}
# Keys whose empty value means something (no recording, the default folder, no file, no
# endpoints, the middle of the soft limits); any other key refuses "" and [].
EMPTY_MEANS_DEFAULT = frozenset(
    {"daemon.record", "daemon.state_dir", "zenoh.config_file", "zenoh.listen", "zenoh.connect", "planner.ready_pose"}
)
# Text keys with a fixed form. The robot id goes into Zenoh keys (where * and $ are wildcards)
# and into the e-stop's file name (where / escapes the state folder).
ROBOT_ID = re.compile(r"[a-z0-9_-]{1,64}")
TEXT_FORMS: dict[str, tuple[re.Pattern, str]] = {
    "robot.id": (ROBOT_ID, "must match [a-z0-9_-]{1,64}: it names the Zenoh keys and the e-stop file"),
    "train.device": (re.compile(r"cpu|cuda(:[0-9]{1,2})?"), "must be cpu, cuda or cuda:N"),
}


def short_repr(value: object) -> str:
    """A value for an error message: a 400-digit integer or a long text is shortened."""
    text = repr(value)
    if isinstance(value, int) and len(text) > 24:
        return f"{text[:12]}... ({len(text.lstrip('-'))} digits)"
    return text if len(text) <= 80 else f"{text[:60]}... ({len(text)} characters)"


def _short_numbers(text: str) -> str:
    """A message with each integer of more than 24 digits shortened, as short_repr does."""
    return re.sub(r"\d{25,}", lambda m: f"{m[0][:12]}... ({len(m[0])} digits)", text)


def check_robot_id(value: object, key: str) -> str:
    """`value` if it is a robot id, else ValueError naming `key` (it goes into Zenoh keys and file names)."""
    if not isinstance(value, str) or not ROBOT_ID.fullmatch(value):
        raise ValueError(f"{key} = {short_repr(value)} {TEXT_FORMS['robot.id'][1]}")
    return value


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
        raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}: {short_repr(value)}")
    return list(zip(args, value, strict=True))


def _check_value(where: str, hint: object, default: object, value: object) -> object:
    """The TOML value as the field's type, or a ConfigError naming `where`."""
    allowed = _allowed(hint)
    if tuple in allowed:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list like {list(default or ())}, got {short_repr(value)}")
        return tuple(_check_value(f"{where}[{i}]", h, None, v) for i, (h, v) in enumerate(_items(where, hint, value)))
    if isinstance(value, bool):
        ok = bool in allowed or object in allowed
    elif isinstance(value, int):
        ok = int in allowed or float in allowed or object in allowed
        if ok and int not in allowed and float in allowed:
            value = _as_float(where, value)
    else:
        ok = isinstance(value, allowed) or object in allowed
    if not ok:
        names = " or ".join(t.__name__ for t in allowed if t is not type(None))
        raise ConfigError(f"{where}: expected {names}, got {short_repr(value)}")
    return value


def _as_float(where: str, value: int) -> float:
    """An integer as a float key's value; one beyond float's range is out of every range."""
    try:
        return float(value)
    except OverflowError:
        raise ConfigError(f"{where}: {short_repr(value)} is far out of range") from None


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_range(where: str, key: str, value: object) -> None:
    """A ConfigError naming `where` unless each number in `value` is finite and in RANGES[key]."""
    items = list(enumerate(value)) if isinstance(value, tuple) else [(None, value)]
    for i, v in items:
        if not _is_number(v):
            continue
        at = where if i is None else f"{where}[{i}]"
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{at}: must be a finite number, got {v}")
        table = RANGES if isinstance(v, float) else INT_RANGES
        bounds = table.get(key if i is None else f"{key}[{i}]") or table.get(key)
        if bounds is not None and not bounds[0] <= v <= bounds[1]:
            lo, hi, unit = bounds
            got = f"{v:g}" if isinstance(v, float) else short_repr(v)
            raise ConfigError(f"{at}: must be in [{lo:g}, {hi:g}]{' ' + unit if unit else ''}, got {got}")


def _check_text(source: str, section: str, label: str, key: str, value: object) -> None:
    """A ConfigError naming the key (of `label`) for a text not of its form, or an empty value it gives no meaning."""
    name = f"{section}.{key}"
    if isinstance(value, str) and name in TEXT_FORMS:
        form, words = TEXT_FORMS[name]
        if not form.fullmatch(value):
            raise ConfigError(f"{source}: [{label}] {key} = {short_repr(value)} {words}")
    if value in ("", ()) and name not in EMPTY_MEANS_DEFAULT:
        raise ConfigError(f"{source}: {label}.{key}: must not be empty")


def checked(source: str, name: str, cls: type, table: object, label: str | None = None) -> object:
    """Section `name`'s dataclass `cls` from a TOML table, every key checked; errors name `label` (the section)."""
    label = label or name
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{label}] must be a table, got {short_repr(table)}")
    defaults = cls()
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        where = f"{source}: {label}.{key}"
        if key not in known:
            raise ConfigError(f"{where}: unknown key; [{label}] has {', '.join(sorted(known))}")
        kwargs[key] = _check_value(where, hints[key], getattr(defaults, key), value)
        _check_text(source, name, label, key, kwargs[key])
        _check_range(where, f"{name}.{key}", kwargs[key])
    try:
        return cls(**kwargs)
    except (ValueError, TypeError, OverflowError) as exc:
        # A message that names its section and key already needs no second "[section]:".
        text = str(exc) if str(exc).startswith(f"[{name}]") else f"[{label}]: {exc}"
        raise ConfigError(f"{source}: {_short_numbers(text)}") from exc
