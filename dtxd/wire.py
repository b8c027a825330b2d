"""The wire format: commands in, the documents out (JSON with "v": 1), and the view's encoded frames.

Both the daemon and its clients use this module; it needs neither Zenoh nor the control core.

Commands arrive over Zenoh as JSON payloads with "v": 1, validated before they act.

A command that fails validation raises CommandError with a message naming the problem; the
bridge answers a `get` with it and drops a bad `put` (counted, logged, published on
dtxd/<robot>/error). Nothing here touches the robot.
"""

from __future__ import annotations

import base64
import json
import math
import re
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

SCHEMA = 1
MAX_VOLUME = 2.0  # the paper's targets are in [0, 2]
MAX_PAYLOAD = 4096  # bytes
MAX_HITS = 64  # hits in one cmd/target payload
MAX_AHEAD = 3600.0  # s: the farthest future a hit may be scheduled
MAX_DEPTH = 8  # nested objects and arrays in one payload; {"hits": [{...}]} is 3
PATTERNS = ("constant", "random", "off")
MAX_SEED = 2**64 - 1  # the random pattern's seed (numpy takes any integer; a bound keeps replies short)
SENDER = re.compile(r"[A-Za-z0-9_.:@-]{1,64}")  # a client's id: "sender" in cmd/target and cmd/clear
SHOWN = 40  # characters of a refused value quoted in an error


@dataclass(frozen=True, order=True)
class Target:
    """One hit asked for: when (host monotonic s) and how loud (task state o).

    `sender` is the id the client gave in its command ("" when none): `cmd/clear` removes one
    sender's hits by it. It takes no part in the order or in equality.
    """

    time: float
    volume: float
    sender: str = field(default="", compare=False)


class CommandError(ValueError):
    """A command that cannot be carried out; the message says why."""


@dataclass(frozen=True)
class PatternCommand:
    pattern: str
    seed: int


@dataclass(frozen=True)
class EstopCommand:
    engage: bool


@dataclass(frozen=True)
class ClearCommand:
    sender: str | None  # None: every client's hits


def _show(value: object) -> str:
    """A refused value for an error message: its repr, cut short (a 400-digit integer is not quoted whole)."""
    text = repr(value)
    return text if len(text) <= SHOWN else f"{text[:SHOWN]}... ({len(text)} characters)"


STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)  # a JSON string, escapes and all
OPEN, CLOSE = np.zeros(256, np.int8), np.zeros(256, np.int8)
OPEN[[0x5B, 0x7B]] = 1  # [ {
CLOSE[[0x5D, 0x7D]] = 1  # ] }


def _depth(payload: bytes) -> int:
    """How deep objects and arrays nest in the payload, brackets inside strings not counted.

    In C, not byte by byte in Python: a flood of 4 KB payloads must cost the daemon little.
    UTF-8 never has these ASCII bytes inside a multi-byte character.
    """
    outside = STRING.sub(b"", payload)
    quote = outside.find(b'"')  # an unterminated string runs to the end
    codes = np.frombuffer(outside if quote < 0 else outside[:quote], np.uint8)
    steps = OPEN[codes].astype(np.int32) - CLOSE[codes]
    return int(max(0, np.cumsum(steps).max(initial=0)))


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
    v = doc.get("v")
    if type(v) is not int or v != SCHEMA:  # JSON true is Python's True == 1, and 1.0 == 1: neither is schema 1
        raise CommandError(f'payload needs "v": {SCHEMA} (an integer), got {_show(v)}')
    return doc


def _number(doc: dict, key: str, lo: float, hi: float) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandError(f"{key!r} must be a finite number, got {_show(value)}")
    try:
        number = float(value)  # a JSON integer has any number of digits: past 1e308 it is no float
    except OverflowError:
        raise CommandError(f"{key!r} must be a finite number, got an integer of {len(str(value))} digits") from None
    if not math.isfinite(number):
        raise CommandError(f"{key!r} must be a finite number, got {_show(value)}")
    if not lo <= number <= hi:
        raise CommandError(f"{key!r} must be in [{lo}, {hi}], got {_show(value)}")
    return number


def _sender(doc: dict) -> str | None:
    """The optional "sender" of a command: None when not given."""
    if "sender" not in doc:
        return None
    sender = doc["sender"]
    if not isinstance(sender, str) or not SENDER.fullmatch(sender):
        raise CommandError(f'"sender" must be 1-64 of A-Z a-z 0-9 _ . : @ -, got {_show(sender)}')
    return sender


def _hit(doc: dict, now_mono: float, now_wall: float, sender: str) -> Target:
    unknown = set(doc) - {"v", "volume", "in", "at", "sender"}
    if unknown:
        raise CommandError(f"unknown field(s) {_show(sorted(unknown))}; a hit has volume and in or at")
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
    return Target(now_mono + ahead, volume, sender)


def parse_target(
    payload: bytes,
    now_mono: float | None = None,
    now_wall: float | None = None,
    offset: Callable[[str], float] | None = None,
) -> list[Target]:
    """cmd/target: {"v":1, "volume":V, "in":S} or "at":UNIX, or {"v":1, "hits":[...]}.

    Either form may carry "sender": the client's id (1-64 of A-Z a-z 0-9 _ . : @ -), which the
    hits keep, so that `cmd/clear` with that sender removes them and no one else's. Zenoh tells
    the daemon nothing of who sent a sample, so the id is the client's to choose and to send.

    `now_wall` is the daemon's wall clock (UNIX s); `offset(sender)` that clock minus the
    sender's (`cmd/sync`, 0 for a sender never synced): an "at" is a time on the sender's clock.
    """
    doc = _decode(payload)
    now_mono = time.monotonic() if now_mono is None else now_mono
    now_wall = time.time() if now_wall is None else now_wall
    sender = _sender(doc) or ""
    if offset is not None:
        now_wall -= offset(sender)  # now on the sender's clock
    if "hits" in doc:
        hits = doc["hits"]
        if set(doc) - {"sender"} != {"v", "hits"} or not isinstance(hits, list) or not hits:
            raise CommandError('"hits" must be a non-empty list of {"volume", "in" | "at"}, beside "v" and "sender"')
        if len(hits) > MAX_HITS:
            raise CommandError(f"{len(hits)} hits in one command; at most {MAX_HITS}")
        for i, h in enumerate(hits):
            if not isinstance(h, dict) or "sender" in h:
                raise CommandError(f'hits[{i}] must be an object of "volume", "in" | "at"')
        try:
            return [_hit(h, now_mono, now_wall, sender) for h in hits]
        except CommandError as exc:
            raise CommandError(f"hits: {exc}") from None
    return [_hit(doc, now_mono, now_wall, sender)]


def parse_pattern(payload: bytes) -> PatternCommand:
    """cmd/pattern: {"v":1, "pattern": "constant" | "random" | "off", "seed": N (optional)}."""
    doc = _decode(payload)
    name = doc.get("pattern")
    if name not in PATTERNS:
        raise CommandError(f'"pattern" must be one of {", ".join(PATTERNS)}, got {_show(name)}')
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise CommandError(f'"seed" must be an integer in [0, 2**64 - 1], got {_show(seed)}')
    return PatternCommand(name, seed)


def parse_estop(payload: bytes) -> EstopCommand:
    """cmd/estop: {"v":1, "estop": true} to stop (torque off), false to clear."""
    doc = _decode(payload)
    engage = doc.get("estop")
    if not isinstance(engage, bool):
        raise CommandError(f'"estop" must be true or false, got {_show(engage)}')
    return EstopCommand(engage)


def parse_clear(payload: bytes) -> ClearCommand:
    """cmd/clear: {"v":1} removes every client's future hits, {"v":1, "sender": ID} one sender's.

    The built-in pattern's hits stay (`cmd/pattern off` stops those).
    """
    doc = _decode(payload)
    unknown = set(doc) - {"v", "sender"}
    if unknown:
        raise CommandError(f'unknown field(s) {_show(sorted(unknown))}; cmd/clear takes "sender" or nothing')
    return ClearCommand(_sender(doc))


def parse_sync(payload: bytes) -> str:
    """cmd/sync: {"v":1, "sender": ID}, whose clock the daemon measures; the sender's id.

    The sender answers queries on `dtxd/clock/<ID>` with its wall time (`parse_clock`).
    """
    doc = _decode(payload)
    unknown = set(doc) - {"v", "sender"}
    if unknown:
        raise CommandError(f'unknown field(s) {_show(sorted(unknown))}; cmd/sync takes "sender"')
    sender = _sender(doc)
    if sender is None:
        raise CommandError('cmd/sync needs "sender": the id whose dtxd/clock/<sender> queryable tells its time')
    return sender


def parse_clock(payload: bytes) -> float:
    """A clock's reply (`dtxd/clock/<sender>`, `dtxd/<robot>/clock`): {"v":1, "time": UNIX s}; its time."""
    return _number(_decode(payload), "time", 0.0, math.inf)


def clock_offset(exchanges: Sequence[tuple[float, float, float]]) -> tuple[float, float]:
    """NTP's estimate from (t0, t, t1) exchanges: our clock before asking, theirs, ours at the reply.

    The exchange with the smallest round trip t1 - t0 is the one least delayed: its offset, our
    clock minus theirs, is (t0 + t1) / 2 - t, and it is wrong by at most half that round trip
    (the uncertainty), whatever the two directions took. (offset, uncertainty), in s.
    """
    if not exchanges:
        raise ValueError("no clock exchanges to estimate an offset from")
    t0, t, t1 = min(exchanges, key=lambda e: e[2] - e[0])
    return (t0 + t1) / 2 - t, max(0.0, t1 - t0) / 2


# -- telemetry documents and JSON encoding ---------------------------------------------
STATE_KEYS = ("time", "tick", "mode", "reason", "angle", "velocity", "torque", "band_peak")
# on state, or not for clients
NOT_CONTROL_KEYS = ("angle", "velocity", "torque", "band_peak", "hit", "t", "servos")


def tick_documents(tick: dict) -> dict[str, dict]:
    """One tick's documents by key, `state`, `control`, and `event/hit` if it struck, from `TickRecord.as_dict()`."""
    docs = {
        "state": {**{k: tick[k] for k in STATE_KEYS}, "o": tick["measured"], "servos": tick.get("servos")},
        "control": {k: v for k, v in tick.items() if k not in NOT_CONTROL_KEYS},
    }
    if tick["hit"]:
        hit = {"time": tick["time"], "volume": tick["measured"], "band_peak": tick["band_peak"], "tick": tick["tick"]}
        docs["event/hit"] = hit
    return docs


def _finite(doc):
    """The document with every non-finite float (NaN, +-inf) replaced by None."""
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    if isinstance(doc, dict):
        return {k: _finite(v) for k, v in doc.items()}
    if isinstance(doc, list | tuple):
        return [_finite(v) for v in doc]
    return doc


def dumps(doc: dict) -> str:
    """A payload: strict JSON (RFC 8259), the schema version "v" first.

    "v" is the schema version and nothing else: a document with a "v" key of its own is refused
    (ValueError), so no field can hide the version. Strict JSON has no NaN or infinity, so every
    non-finite float, at any depth, is sent as null (no value); any JSON parser reads every payload.
    """
    if "v" in doc:
        raise ValueError(f'a payload may not carry a "v" of its own ({doc["v"]!r}): "v" is the schema version')
    body = {"v": SCHEMA, **doc}
    try:
        return json.dumps(body, separators=(",", ":"), allow_nan=False)
    except ValueError:  # a non-finite float somewhere: the slow path, only then
        return json.dumps(_finite(body), separators=(",", ":"), allow_nan=False)


# -- the view's frames ------------------------------------------------------------------
FLOW_STEP = 1 / 32  # flow units per int8 step: +-127 steps cover +-4 units (+-16 px/frame at flow_scale 4)


def camera_jpeg(image: np.ndarray, width: int, quality: int) -> bytes:
    """An RGB frame as a JPEG at most `width` px wide (aspect kept), at `quality` (1..100)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an HxWx3 uint8 RGB frame, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    if w > width:
        image = cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("OpenCV could not encode the camera frame as JPEG")
    return buf.tobytes()


def pack(array: np.ndarray) -> dict:
    """An array as JSON: its dtype, shape and zlib-compressed bytes in base64."""
    data = base64.b64encode(zlib.compress(np.ascontiguousarray(array).tobytes(), 1)).decode("ascii")
    return {"dtype": array.dtype.name, "shape": list(array.shape), "zlib": data}


def unpack(doc: dict) -> np.ndarray:
    """The array of `pack`; ValueError naming what is wrong with a document that is not one."""
    try:
        dtype, shape = np.dtype(doc["dtype"]), tuple(int(n) for n in doc["shape"])
        raw = zlib.decompress(base64.b64decode(doc["zlib"], validate=True))
    except (KeyError, TypeError, ValueError, zlib.error) as exc:
        raise ValueError(f"not a packed array (dtype, shape, zlib): {exc}") from None
    if dtype not in (np.uint8, np.int8) or len(raw) != dtype.itemsize * int(np.prod(shape)):
        raise ValueError(f"a packed array of {len(raw)} bytes does not hold {dtype.name} {list(shape)}")
    return np.frombuffer(raw, dtype).reshape(shape)


def dtxnet_doc(tick: int, time: float, mask: np.ndarray, flow: np.ndarray) -> dict:
    """The `view/dtxnet` document: DTXNET's 64x64 silhouette (0/1) and its flow, quantised to int8."""
    steps = np.clip(np.rint(np.nan_to_num(flow) / FLOW_STEP), -127, 127).astype(np.int8)
    return {
        "tick": tick,
        "time": time,
        "mask": pack(mask.astype(np.uint8)),
        "flow": pack(steps),
        "flow_step": FLOW_STEP,
    }


def read_dtxnet(doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """The silhouette (uint8) and the flow (2 x H x W float32, in flow_scale units) of a `view/dtxnet` document."""
    mask, steps = unpack(doc["mask"]), unpack(doc["flow"])
    if mask.ndim != 2 or steps.shape != (2, *mask.shape):
        raise ValueError(f"view/dtxnet: a mask {list(mask.shape)} needs a flow [2, *mask], got {list(steps.shape)}")
    return mask, steps.astype(np.float32) * float(doc["flow_step"])
