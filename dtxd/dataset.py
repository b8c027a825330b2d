"""Datasets of random-torque runs, as Zarr v3 groups that anyone can open with `zarr`.

One run is one directory `<name>.zarr`. Every per-step array shares axis 0 (the 15 Hz step):

    time (N,) float64 s        angle, velocity, torque, command (N, 2) float32 (rad, rad/s, N m)
    image (N, 64, 64) uint8 0/1   flow (N, 2, 64, 64) float16   o, v (N,) float32
    raw_frames (M, 480, 640, 3) uint8 with raw_index (M,) int64: every k-th camera frame
    background (480, 640, 3) uint8: the empty-scene frame the masks were made against

The group's attributes hold the format, the config, the seed, the versions and `n_steps`, the
number of complete steps. The writer appends a second of steps to every array and only then
raises `n_steps` (Zarr's local store writes each file atomically), so a run killed at any
moment keeps every step up to its last flush, and readers ignore anything beyond `n_steps`.

Every chunk is written, all-zero ones included (`all_chunks` in the attributes), each with a
zstd checksum: Zarr reads a missing chunk as zeros, so `open_run` checks that every chunk up to
`n_steps` is there and decodes, and names the array and the steps of the first one that is not.
"""

from __future__ import annotations

import datetime
import hashlib
import itertools
import json
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

FORMAT = "dtxd-dataset"
VERSION = 1
STEP_ARRAYS = {
    "time": ((), "float64"),
    "angle": ((2,), "float32"),
    "velocity": ((2,), "float32"),
    "torque": ((2,), "float32"),
    "command": ((2,), "float32"),
    "image": ((64, 64), "uint8"),
    "flow": ((2, 64, 64), "float16"),
    "o": ((), "float32"),
    "v": ((), "float32"),
}
# Zarr skips chunks that hold only the fill value (they read back as zeros): this writer writes
# them all, so that a missing chunk file is damage; runs from before it lack `all_chunks`.
_ARRAY_OPTIONS = {"compressors": ZstdCodec(level=0, checksum=True), "config": {"write_empty_chunks": True}}


class DatasetError(ValueError):
    """A dataset that cannot be used; the message names the path and the problem."""


@dataclass
class Step:
    """One recorded control step."""

    time: float
    angle: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray
    command: np.ndarray
    image: np.ndarray
    flow: np.ndarray
    o: float
    v: float


class DatasetWriter:
    """Appends steps to a new run, flushing every `flush_every` steps (crash-safe)."""

    def __init__(
        self,
        path: Path,
        attrs: dict,
        background: np.ndarray,
        frame_shape: tuple[int, int, int] = (480, 640, 3),
        flush_every: int = 15,
    ) -> None:
        if path.exists():
            raise DatasetError(f"{path} exists already; choose a new dataset path")
        self.path = path
        self.flush_every = flush_every
        self._root = zarr.open_group(str(path), mode="w-")

        def create(name: str, shape: tuple[int, ...], chunks: tuple[int, ...], dtype: str) -> zarr.Array:
            return self._root.create_array(name, shape=shape, chunks=chunks, dtype=dtype, **_ARRAY_OPTIONS)

        # The handles keep write_empty_chunks (a run-time setting that `self._root[name]` would lose).
        self._arrays = {}
        for name, (shape, dtype) in STEP_ARRAYS.items():
            chunk = (1024,) if not shape else (flush_every, *shape)
            self._arrays[name] = create(name, (0, *shape), chunk, dtype)
        self._arrays["raw_frames"] = create("raw_frames", (0, *frame_shape), (1, *frame_shape), "uint8")
        self._arrays["raw_index"] = create("raw_index", (0,), (256,), "int64")
        bg = create("background", background.shape, background.shape, "uint8")
        bg[...] = background
        self._root.attrs.update(
            {
                "format": FORMAT,
                "version": VERSION,
                "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                "n_steps": 0,
                "all_chunks": True,
                **attrs,
            }
        )
        self._pending: list[Step] = []
        self._raw: list[tuple[int, np.ndarray]] = []
        # Writing a batch can take tens of ms (chunk files, compression): a thread of its own does
        # it, in order, so a 15 Hz loop that appends never waits for the disk.
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dataset")
        self._error: BaseException | None = None
        self._queued = 0  # steps handed to the writer thread
        self.n_steps = 0  # steps committed on disk

    def append(self, step: Step, raw_frame: np.ndarray | None = None) -> None:
        """Queue one step (and optionally its raw camera frame); every second's batch goes to disk."""
        if raw_frame is not None:
            self._raw.append((self._queued + len(self._pending), raw_frame))
        self._pending.append(step)
        if len(self._pending) >= self.flush_every:
            self._hand_over()

    def _hand_over(self) -> None:
        if self._error is not None:
            raise DatasetError(f"{self.path}: writing failed: {self._error}") from self._error
        if self._pending:
            batch, raw = self._pending, self._raw
            self._pending, self._raw = [], []
            self._queued += len(batch)
            self._pool.submit(self._write, batch, raw)

    def _write(self, batch: list[Step], raw: list[tuple[int, np.ndarray]]) -> None:
        """Write one batch to every array, then commit it by raising n_steps (writer thread)."""
        if self._error is not None:
            return
        try:
            for name in STEP_ARRAYS:
                rows = np.stack([np.asarray(getattr(s, name)) for s in batch])
                self._arrays[name].append(rows.astype(STEP_ARRAYS[name][1]))
            if raw:
                self._arrays["raw_frames"].append(np.stack([f for _, f in raw]))
                self._arrays["raw_index"].append(np.array([i for i, _ in raw], dtype="int64"))
            self.n_steps += len(batch)
            self._root.attrs["n_steps"] = self.n_steps
        except BaseException as exc:  # reported by the next append, flush or close
            self._error = exc

    def wait(self) -> None:
        """Block until every whole batch handed over is on disk; a part-second stays queued."""
        self._pool.submit(lambda: None).result()
        if self._error is not None:
            raise DatasetError(f"{self.path}: writing failed: {self._error}") from self._error

    def flush(self) -> None:
        """Write everything queued and wait until it is on disk."""
        self._hand_over()
        self.wait()

    def set_attr(self, key: str, value: object) -> None:
        self.flush()  # the attributes are written by one thread at a time
        self._root.attrs[key] = value

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self._pool.shutdown(wait=True)


@dataclass
class Run:
    """One run, read back: the per-step arrays up to `n_steps`, and its attributes."""

    path: Path
    attrs: dict
    arrays: dict[str, np.ndarray]
    background: np.ndarray

    @property
    def n_steps(self) -> int:
        return len(self.arrays["time"])

    @property
    def joint_state(self) -> np.ndarray:
        """(N, 6): angle, velocity and torque of both motors, the paper's Joint State."""
        a = self.arrays
        return np.concatenate([a["angle"], a["velocity"], a["torque"]], axis=1)

    @property
    def dataset_id(self) -> str:
        """A short hash of the run's identity (path name, creation time, seed, steps)."""
        key = json.dumps([self.path.name, self.attrs.get("created"), self.attrs.get("seed"), self.n_steps])
        return hashlib.sha256(key.encode()).hexdigest()[:12]


def open_run(path: Path) -> Run:
    """Read a run, checking its format and that every chunk up to `n_steps` is there and decodes.

    A DatasetError names what is wrong: the metadata file, or the array and the steps.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"no dataset at {path}")
    root, attrs = _open_group(path)
    if attrs.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a dtxd dataset (format {attrs.get('format')!r})")
    if attrs.get("version") != VERSION:
        raise DatasetError(f"{path} has dataset version {attrs.get('version')}, this dtxd reads {VERSION}")
    n = attrs.get("n_steps", 0)
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise DatasetError(f"{path}: n_steps in {path / 'zarr.json'} is {n!r}, not a number of steps")
    # Runs from before `all_chunks` may lack all-zero chunks legitimately; their time never is.
    checked = set(STEP_ARRAYS) if attrs.get("all_chunks") is True else {"time"}
    arrays = {}
    for name, (shape, dtype) in STEP_ARRAYS.items():
        arr = _open_array(root, path, name)
        if tuple(arr.shape[1:]) != shape or arr.shape[0] < n or arr.dtype != np.dtype(dtype):
            raise DatasetError(
                f"{path}: array {name!r} is {arr.dtype} of shape {arr.shape}, expected {dtype} of shape {(n, *shape)}"
            )
        if name in checked:
            _check_chunks(arr, path, name, n)
        arrays[name] = _read(arr, path, name, n)
    if n == 0:
        raise DatasetError(f"{path} holds no complete step")
    bg = _open_array(root, path, "background")
    if attrs.get("all_chunks") is True:
        _check_chunks(bg, path, "background", bg.shape[0], unit="rows")
    return Run(path, attrs, arrays, _read(bg, path, "background", bg.shape[0], unit="rows"))


def check_numbers(run: Run, names: tuple[str, ...]) -> None:
    """DatasetError naming the run and the array unless every value of `names` is finite and time increases.

    open_run checks that the bytes are there; this checks what they say, for the users that
    compute on them (training): a NaN angle trains to a NaN loss, a NaN time hides every gap.
    (`o` is NaN by design in a run recorded before calibration: name only the arrays used.)
    """
    for name in names:
        values = run.arrays[name]
        bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
        if bad.any():
            raise DatasetError(
                f"{run.path}: array {name!r} holds NaN or infinite values at {int(bad.sum())} step(s), "
                f"the first at step {int(np.argmax(bad))}"
            )
    time = run.arrays["time"]
    back = np.flatnonzero(np.diff(time) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise DatasetError(f"{run.path}: array 'time' does not increase at step {i} ({time[i - 1]} -> {time[i]} s)")


def _metadata(file: Path) -> dict:
    """The parsed Zarr v3 metadata document at `file`, or a DatasetError naming it."""
    try:
        doc = json.loads(file.read_bytes())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{file} is damaged: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or doc.get("node_type") not in ("group", "array"):
        raise DatasetError(f"{file} is damaged: not Zarr v3 metadata")
    if not isinstance(doc.get("attributes", {}), dict):
        raise DatasetError(f"{file} is damaged: its attributes are not a mapping")
    return doc


def _open_group(path: Path) -> tuple[zarr.Group, dict]:
    meta = path / "zarr.json"
    if not meta.is_file():
        raise DatasetError(f"{path} is not a readable Zarr dataset: no {meta}")
    try:
        doc = _metadata(meta)
        if doc["node_type"] != "group":
            raise DatasetError(f"{meta} describes an array, not a group")
        root = zarr.open_group(str(path), mode="r")
        return root, dict(root.attrs)
    except Exception as exc:
        raise DatasetError(f"{path} is not a readable Zarr dataset: {exc}") from exc


def _open_array(root: zarr.Group, path: Path, name: str) -> zarr.Array:
    meta = path / name / "zarr.json"
    if not meta.is_file():
        raise DatasetError(f"{path} lacks the array {name!r} (no {meta})")
    _metadata(meta)
    try:
        arr = root[name]
    except Exception as exc:
        raise DatasetError(f"{meta}: the array {name!r} cannot be opened: {exc}") from exc
    if not isinstance(arr, zarr.Array):
        raise DatasetError(f"{meta}: {name!r} is not an array")
    return arr


def _chunk_files(arr: zarr.Array, folder: Path, i: int) -> list[Path]:
    """The files of the i-th chunk along axis 0 (every chunk across the other axes)."""
    across = [range(math.ceil(s / c)) for s, c in zip(arr.shape[1:], arr.chunks[1:], strict=True)]
    return [folder / arr.metadata.encode_chunk_key((i, *rest)) for rest in itertools.product(*across)]


def _rows(arr: zarr.Array, i: int, n: int, unit: str) -> str:
    """The rows (steps) below n that the i-th chunk along axis 0 holds, in words."""
    first, last = i * arr.chunks[0], min((i + 1) * arr.chunks[0], n) - 1
    return f"{unit} {first}-{last}" if last > first else f"{unit.rstrip('s')} {first}"


def _check_chunks(arr: zarr.Array, path: Path, name: str, n: int, unit: str = "steps") -> None:
    """Every chunk file holding rows 0..n-1 exists (Zarr would read a missing one as zeros)."""
    missing = [(i, f) for i in range(math.ceil(n / arr.chunks[0])) for f in _chunk_files(arr, path / name, i)]
    missing = [(i, f) for i, f in missing if not f.is_file()]
    if missing:
        i, f = missing[0]
        more = f"; {len(missing) - 1} more chunk(s) missing" if len(missing) > 1 else ""
        raise DatasetError(f"{path}: array {name!r} lacks {_rows(arr, i, n, unit)} (no chunk file {f}{more})")


def _read(arr: zarr.Array, path: Path, name: str, n: int, unit: str = "steps") -> np.ndarray:
    """Rows 0..n-1 of an array; a chunk that does not decode is named with its rows."""
    try:
        return np.asarray(arr[:n])
    except Exception as exc:
        c = arr.chunks[0]
        for i in range(math.ceil(n / c)):
            try:
                arr[i * c : min((i + 1) * c, n)]
            except Exception:
                files = " ".join(str(f) for f in _chunk_files(arr, path / name, i))
                where = _rows(arr, i, n, unit)
                raise DatasetError(f"{path}: array {name!r} cannot be read at {where} ({files}): {exc}") from exc
        raise DatasetError(f"{path}: array {name!r} cannot be read: {exc}") from exc


def raw_frames(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The raw camera frames of a run and the steps they belong to."""
    path = Path(path)
    root, attrs = _open_group(path)
    n = int(attrs.get("n_steps", 0))
    index_arr, frames_arr = _open_array(root, path, "raw_index"), _open_array(root, path, "raw_frames")
    if attrs.get("all_chunks") is True:
        _check_chunks(index_arr, path, "raw_index", index_arr.shape[0], unit="rows")
    index = _read(index_arr, path, "raw_index", index_arr.shape[0], unit="rows")
    keep = index < n
    count = int(keep.sum())
    if attrs.get("all_chunks") is True:
        _check_chunks(frames_arr, path, "raw_frames", count, unit="frames")
    return _read(frames_arr, path, "raw_frames", count, unit="frames"), index[keep]
