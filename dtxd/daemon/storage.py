"""What the daemon writes to disk: the state that survives a restart (the e-stop) and its runs."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from dtxd.config import state_dir
from dtxd.control.recorder import Recorder
from dtxd.dataset import DatasetWriter


def estop_path(cfg, robot: str) -> Path:
    """The e-stop latch of one robot."""
    return state_dir(cfg) / f"estop-{robot}.json"


@contextlib.contextmanager
def recording(
    folder: str, robot: str, attrs: dict, background: np.ndarray, on_failure: Callable[[str], None] | None = None
) -> Iterator[Recorder | None]:
    """A recorder into a new dataset <folder>/run-<robot>-<time>.zarr, closed on exit; None without a folder.

    `on_failure`: see Recorder (the daemon's recorder stops on a write error, and control goes on).
    """
    if not folder:
        yield None
        return
    path = Path(folder) / f"run-{robot}-{time.strftime('%Y%m%d-%H%M%S')}.zarr"
    path.parent.mkdir(parents=True, exist_ok=True)
    recorder = Recorder(DatasetWriter(path, attrs, background), on_failure=on_failure)
    try:
        yield recorder
    finally:
        recorder.close()
