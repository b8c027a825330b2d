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
"""

from __future__ import annotations

import datetime
import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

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
        for name, (shape, dtype) in STEP_ARRAYS.items():
            chunk = (1024,) if not shape else (flush_every, *shape)
            self._root.create_array(name, shape=(0, *shape), chunks=chunk, dtype=dtype)
        self._root.create_array("raw_frames", shape=(0, *frame_shape), chunks=(1, *frame_shape), dtype="uint8")
        self._root.create_array("raw_index", shape=(0,), chunks=(256,), dtype="int64")
        bg = self._root.create_array("background", shape=background.shape, dtype="uint8")
        bg[...] = background
        self._root.attrs.update(
            {
                "format": FORMAT,
                "version": VERSION,
                "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                "n_steps": 0,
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
                self._root[name].append(rows.astype(STEP_ARRAYS[name][1]))
            if raw:
                self._root["raw_frames"].append(np.stack([f for _, f in raw]))
                self._root["raw_index"].append(np.array([i for i, _ in raw], dtype="int64"))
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
    """Read a run, checking its format; a DatasetError names what is wrong."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"no dataset at {path}")
    try:
        root = zarr.open_group(str(path), mode="r")
        attrs = dict(root.attrs)
    except Exception as exc:
        raise DatasetError(f"{path} is not a readable Zarr dataset: {exc}") from exc
    if attrs.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a dtxd dataset (format {attrs.get('format')!r})")
    if attrs.get("version") != VERSION:
        raise DatasetError(f"{path} has dataset version {attrs.get('version')}, this dtxd reads {VERSION}")
    n = int(attrs.get("n_steps", 0))
    arrays = {}
    for name, (shape, _) in STEP_ARRAYS.items():
        try:
            arr = root[name]
        except KeyError:
            raise DatasetError(f"{path} lacks the array {name!r}") from None
        if tuple(arr.shape[1:]) != shape or arr.shape[0] < n:
            raise DatasetError(f"{path}: array {name!r} has shape {arr.shape}, expected ({n}, {shape})")
        try:
            arrays[name] = np.asarray(arr[:n])
        except Exception as exc:
            raise DatasetError(f"{path}: array {name!r} cannot be read: {exc}") from exc
    if n == 0:
        raise DatasetError(f"{path} holds no complete step")
    return Run(path, attrs, arrays, np.asarray(root["background"][...]))


def raw_frames(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The raw camera frames of a run and the steps they belong to."""
    root = zarr.open_group(str(path), mode="r")
    n = int(root.attrs.get("n_steps", 0))
    index = np.asarray(root["raw_index"][:])
    keep = index < n
    return np.asarray(root["raw_frames"][: int(keep.sum())]), index[keep]
