"""How the xdist workers share the cores: the tests that keep a clock first, those that only compute after.

Most of the suite waits on the 15 Hz clock of a twin: a worker that runs such a test holds one
of `slots()` slots, half as many again as there are cores (a real-time test keeps about half a
core busy), and a test marked `cores(n)` holds n: n daemons at once, or a play whose timing is
under test, which a third real-time test beside it would disturb. A test marked
`batch` (lockstep runs, training, fuzzing: it keeps no clock and bounds no time) holds none and
runs under SCHED_IDLE, so a worker beyond the slots fills the time the real-time tests spend
waiting, and yields the CPU whenever they need it. `computing()` does the same for a block
inside a real-time test.

SCHED_IDLE yields the CPU, not the rest of the machine: beside one idle-policy worker the two
arms of the fleet test rebound onto the head after a strike several times a play (a memory-bound
numpy loop under SCHED_IDLE did the same), against a few notes in a hundred without it.
`quiet()` holds the batch tests off for such a block: each batch test holds the `quiet` lock
shared, and `quiet()` takes it alone, behind a turnstile that stops new batch tests meanwhile.

Leaving SCHED_IDLE needs root (CAP_SYS_NICE) or an RLIMIT_NICE that allows it; without root no
test is put there and the suite runs one worker a core (`workers`): beside a fairly shared
batch test a third real-time test would lose ticks.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

CAN_IDLE = os.geteuid() == 0
_slots: Path | None = None
_held: list[int] = []  # the file descriptors of the slots this worker holds
_quiet = False  # this worker is inside quiet(): its own computing() must not wait for it


def slots() -> int:
    """How many tests keep a clock at once: one and a half a core where batch tests can idle
    beneath them (a real-time test mostly waits on its clock), else one a core."""
    cores = os.cpu_count() or 1
    return cores + cores // 2 if CAN_IDLE else cores


def workers() -> int:
    """xdist's worker count for `-n auto`: one a slot, and one more for the batch tests where they can idle."""
    return slots() + 1 if CAN_IDLE else slots()


def configure(folder: Path) -> None:
    """Share the slots in `folder`, the same for all the workers of a run."""
    global _slots
    folder.mkdir(parents=True, exist_ok=True)
    _slots = folder


def _schedule(batch: bool) -> None:
    """Every thread of this process under SCHED_IDLE if `batch`, else under the normal policy.

    SCHED_IDLE, not only nice 19: a waking real-time thread preempts an idle-policy one at once.
    Linux sets the policy thread by thread; children inherit it.
    """
    if not CAN_IDLE:
        return
    policy = os.SCHED_IDLE if batch else os.SCHED_OTHER
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            os.sched_setscheduler(int(tid), policy, os.sched_param(0))


def _free_slot() -> int | None:
    """The locked descriptor of a slot no worker holds, or None if all are held."""
    assert _slots is not None
    for i in range(slots()):
        fd = os.open(_slots / f"slot{i}", os.O_CREAT | os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        return fd
    return None


def hold_slots(n: int = 1) -> None:
    """Run under the normal policy holding n of the core slots, waiting for them to free if they are held.

    A test of several slots takes them one by one as they free, so that the tests of one do not
    starve it; one such test gathers at a time (the `gather` lock), so that two never hold a
    part each and wait on each other.
    """
    _schedule(batch=False)
    if _slots is None or len(_held) == n:
        return
    release_slots(batch=False)
    n = min(n, slots())
    with open(_slots / "gather", "w") as gather:
        if n > 1:
            fcntl.flock(gather, fcntl.LOCK_EX)  # released when the file closes
        while len(_held) < n:
            fd = _free_slot()
            if fd is None:
                time.sleep(0.02)
            else:
                _held.append(fd)


def release_slots(batch: bool = True) -> None:
    """Give the core slots up, and run as a batch test unless `batch` is False."""
    while _held:
        os.close(_held.pop())  # closing the descriptor releases its lock
    if batch:
        _schedule(batch=True)


def _lock(name: str, mode: int) -> int | None:
    """A descriptor holding the slots folder's lock `name` in `mode` (blocking); None outside a configured run."""
    if _slots is None:
        return None
    fd = os.open(_slots / name, os.O_CREAT | os.O_RDWR)
    fcntl.flock(fd, mode)
    return fd


def _unlock(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)


@contextmanager
def batch_running() -> Iterator[None]:
    """A batch test or block: the `quiet` lock shared, once no `quiet()` block waits at the turnstile."""
    if _quiet:
        yield
        return
    _unlock(_lock("turnstile", fcntl.LOCK_SH))
    fd = _lock("quiet", fcntl.LOCK_SH)
    try:
        yield
    finally:
        _unlock(fd)


@contextmanager
def quiet() -> Iterator[None]:
    """A block of a real-time test that no batch test runs beside: it waits for those running to end."""
    global _quiet
    turnstile = _lock("turnstile", fcntl.LOCK_EX)
    try:
        fd = _lock("quiet", fcntl.LOCK_EX)
    finally:
        _unlock(turnstile)  # the batch tests now wait on `quiet` itself
    _quiet = True
    try:
        yield
    finally:
        _quiet = False
        _unlock(fd)


@contextmanager
def computing() -> Iterator[None]:
    """A block of a real-time test that only computes: it runs as a batch test does, then takes its slots again."""
    held = len(_held)
    release_slots()
    try:
        with batch_running():
            yield
    finally:
        if held:
            hold_slots(held)
        else:
            _schedule(batch=False)
