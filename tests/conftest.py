"""Shared fixtures: one twin world per test module (building the model takes ~50 ms)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import zarr

from dtxd.config import Config
from dtxd.dataset import open_run
from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.data import split_windows
from dtxd.dtxnet.model import DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, train
from dtxd.offline.collect import collect
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import calibrate
from sim.world import World


@pytest.fixture(scope="session", autouse=True)
def private_state_dir(tmp_path_factory) -> Path:
    """Daemons started by the tests (in process or as children) keep their e-stop in a folder of the session's."""
    path = tmp_path_factory.mktemp("state")
    os.environ.pop("STATE_DIRECTORY", None)
    os.environ["XDG_STATE_HOME"] = str(path)
    return path / "dtxd"


@pytest.fixture
def world():
    w = World(seed=0)
    yield w
    w.close()


KILL_AT = 900  # steps: 60 s of babbling at 15 Hz


class _Collection:
    """`dtxd collect --sim` in real time, started as soon as the session knows a test needs it.

    It takes a minute of real time, most of it waiting on the 15 Hz clock: the tests that need it
    run last (see pytest_collection_modifyitems), so the others run beside it.
    """

    def __init__(self, kill_at: int, timeout: float = 150.0) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="dtxd-collect-"))
        self.path, self.log = self.folder / "babble.zarr", self.folder / "collect.log"
        with self.log.open("w") as err:
            argv = [sys.executable, "-m", "dtxd.cli", "collect", "--sim", "--steps", "4500", "--out", str(self.path)]
            self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        self.flushed = 0
        self._killer = threading.Thread(target=self._kill_at, args=(kill_at, timeout), daemon=True)
        self._killer.start()

    def _kill_at(self, steps: int, timeout: float) -> None:
        """SIGKILL once `steps` are flushed (or at the timeout), whenever a test asks for the run."""
        deadline = time.monotonic() + timeout
        try:
            while self.flushed < steps and time.monotonic() < deadline and self.proc.poll() is None:
                time.sleep(0.5)  # polls the dataset's own counter, which the writer updates every flush
                if (self.path / "zarr.json").exists():
                    self.flushed = int(zarr.open_group(str(self.path), mode="r").attrs.get("n_steps", 0))
        finally:
            self.stop()

    def wait(self) -> int:
        """The steps flushed before the kill."""
        self._killer.join()
        return self.flushed

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)


_collection: _Collection | None = None


def _needs_collection(item: pytest.Item) -> bool:
    return "killed_run" in getattr(item, "fixturenames", ())


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests on the killed collection last, so that it runs beside the rest."""
    items.sort(key=_needs_collection)  # stable: the order within each group is kept


def pytest_itemcollected(item: pytest.Item) -> None:
    """A test on the killed collection waits a minute for it: slow (before -m selects)."""
    if _needs_collection(item):
        item.add_marker(pytest.mark.slow)


def pytest_collection_finish(session: pytest.Session) -> None:
    global _collection
    if any(_needs_collection(item) for item in session.items):
        _collection = _Collection(KILL_AT)


def pytest_sessionfinish(session: pytest.Session) -> None:
    if _collection is not None:
        _collection.stop()
        shutil.rmtree(_collection.folder, ignore_errors=True)


@pytest.fixture(scope="session")
def killed_run() -> tuple[Path, int]:
    """A run of `dtxd collect --sim` killed with SIGKILL; its path and the steps flushed before."""
    assert _collection is not None, "the collection starts when the session's tests are known"
    flushed = _collection.wait()
    log = _collection.log.read_text()[-2000:]
    assert flushed >= KILL_AT, f"collection stopped early (rc {_collection.proc.returncode}): {log}"
    return _collection.path, flushed


@pytest.fixture(scope="session")
def lockstep_run(tmp_path_factory) -> Path:
    """60 s of the paper's babbling, collected on the lockstep world (seconds, not a minute)."""
    return collect(Config(), tmp_path_factory.mktemp("lockstep") / "babble.zarr", sim=True, steps=900, lockstep=True)


@pytest.fixture(scope="session")
def small_model(lockstep_run, tmp_path_factory) -> Path:
    """A 3+ DTXNET trained for a few epochs on the session's lockstep run."""
    run = open_run(lockstep_run)
    cal = calibrate(run.arrays["v"])
    cfg = TrainConfig(epochs=3, train_fraction=0.6)
    windows = split_windows([run], cfg.T_train, cal, cfg.train_fraction)
    path = tmp_path_factory.mktemp("model") / "dtxnet-3+.pt"
    checkpoint.save(
        path, train(DTXNetConfig(type="3+"), windows, cfg), cfg, windows.normalisation, cal, ImageConfig(), []
    )
    return path
