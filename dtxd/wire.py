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
import time
import zlib
from dataclasses import dataclass

import cv2
import numpy as np

SCHEMA = 1
MAX_VOLUME = 2.0  # the paper's targets are in [0, 2]
MAX_PAYLOAD = 4096  # bytes
MAX_HITS = 64  # hits in one cmd/target payload
MAX_AHEAD = 3600.0  # s: the farthest future a hit may be scheduled
MAX_DEPTH = 8  # nested objects and arrays in one payload; {"hits": [{...}]} is 3
PATTERNS = ("constant", "random", "off")


@dataclass(frozen=True, order=True)
class Target:
    """One hit asked for: when (host monotonic s) and how loud (task state o)."""

    time: float
    volume: float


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


# -- telemetry documents and JSON encoding ---------------------------------------------
STATE_KEYS = ("time", "tick", "mode", "reason", "angle", "velocity", "torque", "band_peak")
NOT_CONTROL_KEYS = ("angle", "velocity", "torque", "band_peak", "hit", "t")  # on state, or not for clients


def tick_documents(tick: dict) -> dict[str, dict]:
    """One tick's documents by key, `state`, `control`, and `event/hit` if it struck, from `TickRecord.as_dict()`."""
    docs = {
        "state": {**{k: tick[k] for k in STATE_KEYS}, "o": tick["measured"]},
        "control": {k: v for k, v in tick.items() if k not in NOT_CONTROL_KEYS},
    }
    if tick["hit"]:
        docs["event/hit"] = {"time": tick["time"], "volume": tick["measured"], "band_peak": tick["band_peak"]}
        docs["event/hit"]["tick"] = tick["tick"]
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
