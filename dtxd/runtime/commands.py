"""Commands that arrive over Zenoh: JSON payloads with "v": 1, validated before they act.

A command that fails validation raises CommandError with a message naming the problem; the
bridge answers a `get` with it and drops a bad `put` (counted, logged, published on
dtxd/<robot>/error). Nothing here touches the robot.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

from dtxd.runtime.timeline import MAX_VOLUME, Target

SCHEMA = 1
MAX_PAYLOAD = 4096  # bytes
MAX_HITS = 64  # hits in one cmd/target payload
MAX_AHEAD = 3600.0  # s: the farthest future a hit may be scheduled
MAX_DEPTH = 8  # nested objects and arrays in one payload; {"hits": [{...}]} is 3
PATTERNS = ("constant", "random", "off")


class CommandError(ValueError):
    """A command that cannot be carried out; the message says why."""


@dataclass(frozen=True)
class PatternCommand:
    pattern: str
    seed: int


@dataclass(frozen=True)
class EstopCommand:
    engage: bool


def _depth(payload: bytes) -> int:
    """How deep objects and arrays nest in the payload, brackets inside strings not counted."""
    depth = deepest = 0
    in_string = escaped = False
    for byte in payload:  # UTF-8 never has these ASCII bytes inside a multi-byte character
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # "
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):  # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif byte in (0x5D, 0x7D):  # ] }
            depth -= 1
    return deepest


def _decode(payload: bytes) -> dict:
    if len(payload) > MAX_PAYLOAD:
        raise CommandError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    # Checked before json, whose recursion would end in a RecursionError: only when it could matter.
    if payload.count(b"[") + payload.count(b"{") > MAX_DEPTH and (depth := _depth(payload)) > MAX_DEPTH:
        raise CommandError(f"payload nests too deeply: {depth} levels of objects and arrays, at most {MAX_DEPTH}")
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CommandError(f"payload is not JSON: {exc}") from None
    except RecursionError:
        raise CommandError(f"payload nests too deeply: at most {MAX_DEPTH} levels of objects and arrays") from None
    if not isinstance(doc, dict):
        raise CommandError("payload must be a JSON object")
    if doc.get("v") != SCHEMA:
        raise CommandError(f'payload needs "v": {SCHEMA}, got {doc.get("v")!r}')
    return doc


def _number(doc: dict, key: str, lo: float, hi: float) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CommandError(f"{key!r} must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise CommandError(f"{key!r} must be in [{lo}, {hi}], got {value}")
    return float(value)


def _hit(doc: dict, now_mono: float, now_wall: float) -> Target:
    unknown = set(doc) - {"v", "volume", "in", "at"}
    if unknown:
        raise CommandError(f"unknown field(s) {sorted(unknown)}; a hit has volume and in or at")
    volume = _number(doc, "volume", 0.0, MAX_VOLUME)
    if ("in" in doc) == ("at" in doc):
        raise CommandError('give exactly one of "in" (s from now) or "at" (UNIX time, s)')
    if "in" in doc:
        ahead = _number(doc, "in", 0.0, MAX_AHEAD)
    else:
        at = _number(doc, "at", 0.0, math.inf)
        ahead = at - now_wall
        if ahead < 0:
            raise CommandError(f'"at" {at:.3f} is {-ahead:.3f} s in the past')
        if ahead > MAX_AHEAD:
            raise CommandError(f'"at" is more than {MAX_AHEAD:.0f} s ahead')
    return Target(now_mono + ahead, volume)


def parse_target(payload: bytes, now_mono: float | None = None, now_wall: float | None = None) -> list[Target]:
    """cmd/target: {"v":1, "volume":V, "in":S} or "at":UNIX, or {"v":1, "hits":[...]}."""
    doc = _decode(payload)
    now_mono = time.monotonic() if now_mono is None else now_mono
    now_wall = time.time() if now_wall is None else now_wall
    if "hits" in doc:
        hits = doc["hits"]
        if set(doc) != {"v", "hits"} or not isinstance(hits, list) or not hits:
            raise CommandError('"hits" must be a non-empty list of {"volume", "in" | "at"}, alone with "v"')
        if len(hits) > MAX_HITS:
            raise CommandError(f"{len(hits)} hits in one command; at most {MAX_HITS}")
        for i, h in enumerate(hits):
            if not isinstance(h, dict):
                raise CommandError(f"hits[{i}] must be an object")
        try:
            return [_hit(h, now_mono, now_wall) for h in hits]
        except CommandError as exc:
            raise CommandError(f"hits: {exc}") from None
    return [_hit(doc, now_mono, now_wall)]


def parse_pattern(payload: bytes) -> PatternCommand:
    """cmd/pattern: {"v":1, "pattern": "constant" | "random" | "off", "seed": N (optional)}."""
    doc = _decode(payload)
    name = doc.get("pattern")
    if name not in PATTERNS:
        raise CommandError(f'"pattern" must be one of {", ".join(PATTERNS)}, got {name!r}')
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise CommandError(f'"seed" must be a non-negative integer, got {seed!r}')
    return PatternCommand(name, seed)


def parse_estop(payload: bytes) -> EstopCommand:
    """cmd/estop: {"v":1, "estop": true} to stop (torque off), false to clear."""
    doc = _decode(payload)
    engage = doc.get("estop")
    if not isinstance(engage, bool):
        raise CommandError(f'"estop" must be true or false, got {engage!r}')
    return EstopCommand(engage)
