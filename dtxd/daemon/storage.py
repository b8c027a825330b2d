"""What the daemon writes to disk: the state that survives a restart (the e-stop) and its runs."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from dtxd.control.recorder import Recorder
from dtxd.dataset import DatasetWriter


def state_dir(cfg) -> Path:
    """Where the daemon keeps what must survive a restart (the e-stop).

    [daemon] state_dir, else systemd's $STATE_DIRECTORY (StateDirectory=dtxd: /var/lib/dtxd), else
    $XDG_STATE_HOME/dtxd (~/.local/state/dtxd).
    """
    if cfg.daemon.state_dir:
        return Path(cfg.daemon.state_dir)
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    return Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "dtxd"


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
