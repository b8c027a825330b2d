"""Reading an .rrd recording back with rerun's own API: when each entity was logged, and what."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader


def times(path: Path, timeline: str = "time") -> dict[str, np.ndarray]:
    """The sorted times (s) at which each entity was logged on `timeline`, by entity path; static data left out."""
    found: dict[str, list[np.ndarray]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.is_static or timeline not in chunk.timeline_names:
            continue
        found.setdefault(chunk.entity_path, []).append(_seconds(chunk.to_record_batch().column(timeline).to_numpy()))
    return {e: np.sort(np.concatenate(parts)) for e, parts in found.items()}


def _seconds(values: np.ndarray) -> np.ndarray:
    """A timeline's values as floats: timestamps and durations in s, sequences (ticks) as they are."""
    if values.dtype.kind == "M":
        return values.astype("datetime64[ns]").astype(np.int64) / 1e9
    if values.dtype.kind == "m":
        return values.astype("timedelta64[ns]").astype(np.int64) / 1e9
    return values.astype(float)


def column(path: Path, entity: str, component: str) -> list:
    """Every value logged for `component` (e.g. "Scalars:scalars") of `entity`, in file order."""
    values: list = []
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                values += batch.column(component).to_pylist()
    return values


def rate(t: np.ndarray) -> float:
    """Mean rate (Hz) of the events at times t."""
    return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0
