"""Shared fixtures: one twin world per test module (building the model takes ~50 ms)."""

from __future__ import annotations

import os

# Before torch loads, here and in every process a test starts: xdist workers share the two
# cores, and torch's OpenMP threads that spin while they wait would take the other's core.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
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
from dtxd.sim.world import World
from tests.support import cores
from tests.support.loopback import wait_for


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


KILL_AT = 600  # steps: 40 s of babbling at 15 Hz


class _Collection:
    """`dtxd collect --sim` in real time, started as soon as the session knows a test needs it.

    It takes a minute of real time, most of it waiting on the 15 Hz clock: the tests that need it
    run last (see pytest_collection_modifyitems), so the others run beside it. Under pytest-xdist
    the first worker that needs it starts it in a folder all workers share, and its killer writes
    the steps flushed to `flushed` there for the others to read.
    """

    def __init__(self, folder: Path, kill_at: int, timeout: float = 150.0) -> None:
        self.folder = folder
        self.path, self.log, self.result = folder / "babble.zarr", folder / "collect.log", folder / "flushed"
        with self.log.open("w") as err:
            argv = [sys.executable, "-m", "dtxd.cli", "collect", "--sim", "--steps", "4500", "--out", str(self.path)]
            self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        self._killer = threading.Thread(target=self._kill_at, args=(kill_at, timeout), daemon=True)
        self._killer.start()

    def _kill_at(self, steps: int, timeout: float) -> None:
        """SIGKILL once `steps` are flushed (or at the timeout), whenever a test asks for the run."""
        deadline, flushed = time.monotonic() + timeout, 0
        try:
            while flushed < steps and time.monotonic() < deadline and self.proc.poll() is None:
                time.sleep(0.5)  # polls the dataset's own counter, which the writer updates every flush
                if (self.path / "zarr.json").exists():
                    flushed = int(zarr.open_group(str(self.path), mode="r").attrs.get("n_steps", 0))
        finally:
            self.stop()
            self.result.write_text(f"{flushed} {self.proc.returncode}")

    def wait(self) -> None:
        self._killer.join()

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)


_collection: _Collection | None = None


def _shared_root(config: pytest.Config) -> Path:
    """The run's temporary root, the same for every xdist worker."""
    root = config._tmp_path_factory.getbasetemp()
    return root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root


def _shared_folder(config: pytest.Config) -> Path:
    """The killed collection's folder."""
    return _shared_root(config) / "killed-collection"


def _built_once(config: pytest.Config, name: str, build: Callable[[Path], Path]) -> Path:
    """What `build(folder)` makes, once a run: the first xdist worker to ask builds it, the others wait for it."""
    folder = _shared_root(config) / name
    done, failed = folder / "done", folder / "failed"
    try:
        folder.mkdir()
    except FileExistsError:
        assert wait_for(lambda: done.exists() or failed.exists(), 900), f"{name} was not built in 15 min"
        assert not failed.exists(), f"{name}: the worker that built it failed: {failed.read_text()}"
        return Path(done.read_text())
    try:
        path = build(folder)
    except BaseException as exc:
        failed.write_text(repr(exc))
        raise
    done.write_text(str(path))
    return path


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    return cores.workers()


def _slots(item: pytest.Item | None) -> int | None:
    """The core slots a test holds: 0 if `batch`, n if `cores(n)`, else 1; None for no test."""
    if item is None:
        return None
    if item.get_closest_marker("batch"):
        return 0
    marker = item.get_closest_marker("cores")
    return marker.args[0] if marker else 1


def pytest_sessionstart(session: pytest.Session) -> None:
    cores.configure(_shared_root(session.config) / "core-slots")
    # A shell starts `./dev test &` with SIGINT ignored, and an ignored signal stays ignored in
    # every child: the tests' Ctrl-C (SIGINT) would then not reach a `dtxd play`. A handler
    # resets to the default in a child, as a terminal starts a command.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """A real-time test runs in core slots, a batch test outside them under SCHED_IDLE (support/cores.py)."""
    slots = _slots(item)
    if slots:
        cores.hold_slots(slots)
        yield
    else:
        cores.release_slots()
        with cores.batch_running():
            yield
    if _slots(nextitem) != slots or nextitem.path != item.path:
        cores.release_slots()


def _needs_collection(item: pytest.Item) -> bool:
    return "killed_run" in getattr(item, "fixturenames", ())


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The files with slow tests first, so that xdist's workers end together, each file's tests
    together; those on the killed collection last, so that it runs beside the rest."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    many = {item.path for item in items if item.get_closest_marker("cores")}  # first: the slots are free then
    items.sort(key=lambda item: (_needs_collection(item), item.path not in many, item.path not in slow_files))


def pytest_itemcollected(item: pytest.Item) -> None:
    """A test on the killed collection waits a minute for it: slow (before -m selects)."""
    if _needs_collection(item):
        item.add_marker(pytest.mark.slow)


def pytest_collection_finish(session: pytest.Session) -> None:
    global _collection
    if not any(_needs_collection(item) for item in session.items):
        return
    folder = _shared_folder(session.config)
    try:
        folder.mkdir()  # atomic: one worker of an xdist run owns the collection
    except FileExistsError:
        return
    _collection = _Collection(folder, KILL_AT)


def pytest_sessionfinish(session: pytest.Session) -> None:
    if _collection is None:
        return
    if os.environ.get("PYTEST_XDIST_WORKER"):
        _collection.wait()  # another worker may still wait for it
    else:
        _collection.stop()


@pytest.fixture(scope="session")
def killed_run(pytestconfig: pytest.Config) -> tuple[Path, int]:
    """A run of `dtxd collect --sim` killed with SIGKILL; its path and the steps flushed before."""
    folder = _shared_folder(pytestconfig)
    assert wait_for(lambda: (folder / "flushed").exists(), 200), "the collection starts when the tests are known"
    flushed, rc = (folder / "flushed").read_text().split()
    log = (folder / "collect.log").read_text()[-2000:]
    assert int(flushed) >= KILL_AT, f"collection stopped early (rc {rc}): {log}"
    return folder / "babble.zarr", int(flushed)


@pytest.fixture(scope="session")
def lockstep_run(pytestconfig: pytest.Config) -> Path:
    """60 s of the paper's babbling, collected on the lockstep world (seconds, not a minute); read only."""

    def build(folder: Path) -> Path:
        return collect(Config(), folder / "babble.zarr", sim=True, steps=900, lockstep=True)

    return _built_once(pytestconfig, "lockstep-run", build)


@pytest.fixture(scope="session")
def small_model(lockstep_run: Path, pytestconfig: pytest.Config) -> Path:
    """A 3+ DTXNET trained for a few epochs on the session's lockstep run."""

    def build(folder: Path) -> Path:
        run = open_run(lockstep_run)
        cal = calibrate(run.arrays["v"])
        cfg = TrainConfig(epochs=3, train_fraction=0.6, threads=1)  # the other xdist workers share the cores
        windows = split_windows([run], cfg.T_train, cal, cfg.train_fraction)
        model = train(DTXNetConfig(type="3+"), windows, cfg)
        checkpoint.save(folder / "dtxnet-3+.pt", model, cfg, windows.normalisation, cal, ImageConfig(), [])
        return folder / "dtxnet-3+.pt"

    return _built_once(pytestconfig, "small-model", build)
