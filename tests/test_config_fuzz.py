"""Issue 23, item 4: every key of every section, set to a bad value, ends in one line naming it.

For each key of each section of Config (found by walking the dataclasses, so a new key is
fuzzed too) the test writes a TOML file with the key set to a wrong type, to each side of its
range, to NaN, to huge values (1e300 and a 400-digit integer) and to empty values ("" and []).
Each try must raise ConfigError with one line naming the file and the key, never another
exception. Where an empty value means something (EMPTY_MEANS_DEFAULT), it must load instead.
A few tries go through `dtxd.cli.main` for the exit code.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from pathlib import Path

import pytest

from dtxd.cli import main
from dtxd.config import Config, load
from dtxd.settings import EMPTY_MEANS_DEFAULT, INT_RANGES, RANGES, ConfigError, _allowed

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

BIG = "1" + "0" * 400  # a 400-digit integer: beyond float, fine for TOML and Python's int
# Ranges that a section's dataclass checks itself, so that RANGES and INT_RANGES leave them out.
OWN_RANGES = {
    "xm430.zero_position": (0, 4095),
    "xm430.return_delay_time": (0, 254),
    "xm430.watchdog": (1, 127),
    "image.size": (64, 64),
    "sound.window": (256, 480_000),
    "collect.camera_workers": (0, 16),
    "view.width": (16, 1920),
    "view.quality": (1, 100),
}
# Texts that have a fixed form, and values of it that must be refused.
BAD_TEXT = {
    "robot.id": ['"*"', '"x/../../escaped"', '"a#b?c"', '"$*"', '"Wadaiko"', f'"{"a" * 65}"'],
    "mic.latency": ['"bogus"'],
    "planner.preset": ['"bogus"'],
    "daemon.pattern": ['"bogus"'],
    "zenoh.mode": ['"bogus"'],
    "train.device": ['"gpu"', '"cuda:x"'],
}


def _keys() -> list[tuple[str, str, object, object]]:
    """(section, key, type hint, default) of every key of every section."""
    out = []
    for section in dataclasses.fields(Config):
        value = getattr(Config(), section.name)
        hints = typing.get_type_hints(type(value))
        out += [(section.name, f.name, hints[f.name], getattr(value, f.name)) for f in dataclasses.fields(value)]
    return out


def _toml(value: object) -> str:
    """A Python value as a TOML literal (floats keep their point, NaN is nan)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple | list):
        return f"[{', '.join(_toml(v) for v in value)}]"
    return str(value)


def _wrong_types(hint: object) -> list[str]:
    """TOML literals of a type the key does not admit."""
    allowed = _allowed(hint)
    numeric = int in allowed or float in allowed
    tries = ["{ a = 1 }"]  # a table fits no key
    if tuple in allowed:
        args = typing.get_args(hint)
        item = args[0] if args else str
        return [*tries, '"bogus"', "[true, true]" if item is not str else "[1, 2]"]
    tries += [] if str in allowed else ['"bogus"']
    tries += [] if bool in allowed else ["true"]
    tries += [] if numeric or bool in allowed else ["7"]
    tries += [] if float in allowed else ["0.5"]
    return [*tries, "[1, 2]"]


def _ranges(key: str) -> dict[int | None, tuple[float, float]]:
    """The key's bounds: None for the key (each item of a tuple), i for position i alone."""
    table = {**RANGES, **INT_RANGES, **OWN_RANGES}
    spans = {int(k[len(key) + 1 : -1]): v[:2] for k, v in table.items() if k.startswith(f"{key}[")}
    whole = table.get(key)
    return {None: whole[:2], **spans} if whole else spans


def _number(hint: object, at: int | None) -> type:
    """int or float: the kind of number the key (or its item at position `at`) takes."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        hint = args[0] if at is None or args[-1] is Ellipsis else args[at]
    return float if float in _allowed(hint) else int


def _put(default: object, at: int | None, v: object) -> object:
    """`v` as the key's value: the default tuple with `v` at `at` (at every position for None)."""
    if not isinstance(default, tuple):
        return v
    return [v if at in (None, i) else d for i, d in enumerate(default)] or [v]


def _out_of_range(key: str, hint: object, default: object) -> list[str]:
    """Values beyond each bound of the key's range, by the width of the range (at least 1)."""
    out = []
    for at, (lo, hi) in _ranges(key).items():
        kind, gap = _number(hint, at), max(1, hi - lo)
        out += [_toml(_put(default, at, kind(v))) for v in (lo - gap, hi + gap)]
    return out


def _like(default: object, literal: str) -> list[str]:
    """`literal` as the key's value, or as each item of a tuple key (at least one)."""
    if isinstance(default, tuple):
        return [f"[{', '.join([literal] * max(1, len(default)))}]"]
    return [literal]


def _bad_values(section: str, key: str, hint: object, default: object) -> dict[str, list[str]]:
    """The tries for one key, by kind."""
    name = f"{section}.{key}"
    huge = [v for lit in ("1e300", "-1e300", BIG, f"-{BIG}") for v in _like(default, lit)]
    empty = [lit for lit in ('""', "[]") if not _means_default(name, hint, lit)]
    return {
        "wrong type": _wrong_types(hint) + BAD_TEXT.get(name, []),
        "out of range": _out_of_range(name, hint, default),
        "nan": _like(default, "nan"),
        "huge": huge,
        "empty": empty,
    }


def _means_default(name: str, hint: object, literal: str) -> bool:
    """Whether an empty `literal` is a meaningful value of the key (no recording, no endpoints...)."""
    kind = tuple if literal == "[]" else str
    return name in EMPTY_MEANS_DEFAULT and kind in _allowed(hint)


def _names(message: str, section: str, key: str) -> bool:
    """Whether an error message names the key: section.key, or [section] and the key's name."""
    return f"{section}.{key}" in message or (f"[{section}]" in message and re.search(rf"\b{key}\b", message))


KEYS = _keys()


@pytest.mark.parametrize(("section", "key", "hint", "default"), KEYS, ids=[f"{s}.{k}" for s, k, _, _ in KEYS])
def test_every_bad_value_of_every_key_is_refused_naming_it(
    tmp_path: Path, section: str, key: str, hint: object, default: object
) -> None:
    path = tmp_path / "dtxd.toml"
    failures = []
    for kind, values in _bad_values(section, key, hint, default).items():
        for value in values:
            path.write_text(f"[{section}]\n{key} = {value}\n")
            try:
                load(path)
            except ConfigError as exc:
                msg = str(exc)
                if "\n" in msg or str(path) not in msg or not _names(msg, section, key):
                    failures.append(f"{kind} {value[:40]}: {msg[:300]!r}")
            except Exception as exc:  # the bug this test is for: anything but a ConfigError
                failures.append(f"{kind} {value[:40]}: {type(exc).__name__}: {str(exc)[:200]}")
            else:
                failures.append(f"{kind} {value[:40]}: accepted")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("key", sorted(EMPTY_MEANS_DEFAULT))
def test_an_empty_value_that_means_the_default_still_loads(tmp_path: Path, key: str) -> None:
    section, name = key.split(".")
    literal = "[]" if isinstance(getattr(getattr(Config(), section), name), tuple) else '""'
    path = tmp_path / "dtxd.toml"
    path.write_text(f"[{section}]\n{name} = {literal}\n")
    assert getattr(getattr(load(path), section), name) in ("", ())


def test_every_key_is_fuzzed() -> None:
    """The walk over the dataclasses finds each key, with every kind of try but ranges where none exists."""
    assert len(KEYS) == sum(len(dataclasses.fields(getattr(Config(), s.name))) for s in dataclasses.fields(Config))
    for section, key, hint, default in KEYS:
        tries = _bad_values(section, key, hint, default)
        assert tries["wrong type"] and tries["nan"] and tries["huge"], f"{section}.{key}"


CLI_CASES = [
    ('[mic]\nlatency = "bogus"\n', "mic.latency"),
    ("[d435]\nqueue_size = 0\n", "d435.queue_size"),
    (f"[xm430]\nbaudrate = {BIG}\n", "xm430.baudrate"),
    ('[robot]\nid = "*"\n', "[robot] id"),
    ("[collect]\nrate = nan\n", "collect.rate"),
    ('[train]\ndevice = "gpu"\n', "[train] device"),
    ('[zenoh]\nmode = ""\n', "zenoh.mode"),
    ("[control]\nalpha = 1e300\n", "control.alpha"),
]


@pytest.mark.parametrize(("text", "named"), CLI_CASES, ids=[named for _, named in CLI_CASES])
def test_the_cli_exits_with_the_config_code_and_one_line(tmp_path: Path, capsys, text: str, named: str) -> None:
    path = tmp_path / "dtxd.toml"
    path.write_text(text)
    assert main(["run", "--sim", "--seconds", "1", "--config", str(path)]) == 78  # EX_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dtxd: error: ") and named in err[0] and str(path) in err[0]
