"""Real-time scheduling of the control path: SCHED_FIFO where allowed, memory locked, said once.

The control thread calls `enter` at its start ([daemon] rt_priority; 0: off). It asks SCHED_FIFO
at that priority for itself (Linux: sched_setscheduler on TID 0 is the calling thread) and for
the threads it waits on every tick: the servo bus thread (drivers.xm430's single-worker pool,
named "xm430-bus"), whose reply the tick's read and write wait for. The camera and audio
callbacks only fill the state cache, which the tick reads without waiting, so they stay as they
are. It then locks the memory (mlockall) when the locked-memory limit allows it, so that no page
fault of the control path waits for the disk.

Without the right (no CAP_SYS_NICE and RLIMIT_RTPRIO below the priority), the daemon runs as
before, says so in one log line, and status' `scheduling` says what it got.

The GIL: a FIFO thread that waits for the GIL waits for whichever thread holds it, until that
one releases it (blocking I/O, or the 5 ms switch interval). What FIFO buys here is the core:
the control thread wakes at its deadline on a busy machine instead of queueing behind other
processes; among the daemon's own threads the GIL still serialises. Not measured yet (issue 35): which
of the daemon's threads hold the GIL while a tick waits, and what FIFO does to the soaks'
overruns; the bus thread is included because the tick blocks on its reply.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import resource
import threading

log = logging.getLogger("dtxd")
WAITED_ON = ("xm430-bus",)  # name prefixes of the threads the control thread waits on each tick
MCL_CURRENT, MCL_FUTURE = 1, 2


def _lock_memory() -> str | None:
    """mlockall(current and future) when the limit allows it; None, or why not."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
        return f"RLIMIT_MEMLOCK is {soft} bytes (the unit's LimitMEMLOCK=infinity lifts it)"
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return f"mlockall: {os.strerror(ctypes.get_errno())}"
    return None


def enter(priority: int) -> dict:
    """Give the calling (control) thread and the threads it waits on SCHED_FIFO at `priority`; what it got."""
    got = {"policy": "other", "priority": 0, "requested": priority, "threads": [], "memory_locked": False}
    if priority <= 0:
        got["reason"] = "off ([daemon] rt_priority = 0)"
        return got
    param = os.sched_param(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, param)
    except OSError as exc:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        got["reason"] = f"no real-time right ({exc.strerror}; RLIMIT_RTPRIO {soft}, no CAP_SYS_NICE)"
        log.warning("scheduling: the control thread runs SCHED_OTHER as any process: %s", got["reason"])
        return got
    got.update(policy="fifo", priority=priority, threads=["control"])
    for t in threading.enumerate():
        if t.native_id is not None and t.name.startswith(WAITED_ON):
            try:
                os.sched_setscheduler(t.native_id, os.SCHED_FIFO, param)
                got["threads"].append(t.name)
            except OSError:
                pass  # the thread ended meanwhile
    why = _lock_memory()
    got["memory_locked"] = why is None
    if why is not None:
        got["reason"] = f"memory not locked: {why}"
    log.info(
        "scheduling: SCHED_FIFO %d for %s; memory %s",
        priority,
        ", ".join(got["threads"]),
        "locked" if why is None else f"not locked ({why})",
    )
    return got


def current() -> dict:
    """The calling thread's policy and priority, as the kernel has them."""
    policy = os.sched_getscheduler(0)
    name = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}.get(policy, str(policy))
    return {"policy": name, "priority": os.sched_getparam(0).sched_priority}
