"""The status document (queryable dtxd/<robot>/status): what the daemon is, and how it is doing."""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Protocol

from dtxd.versions import versions


class Running(Protocol):
    """What the status document reads of a running daemon (dtxd.daemon.service.Daemon)."""

    robot: str
    mode: str
    reason: str
    pattern: Any
    safety: Any
    timeline: Any
    started: float
    task: Any
    supervisor: Any
    bridge: Any
    view: Any
    devices: Any
    recorder: Any
    clocks: Any


def identity(daemon: Any) -> dict:
    """The part that does not change while the daemon runs, computed once (versions() reads package metadata)."""
    d = daemon
    return {
        "robot": d.robot,
        "sim": d.sim,
        "controller": d.controller.name,
        "model": {
            "path": d.cfg.daemon.model if d.checkpoint else None,
            "type": d.checkpoint.type if d.checkpoint else None,
            "sha256": d.model_hash,
        },
        "trained": d.trained.as_dict(),
        "planner": dataclasses.asdict(d.cfg.planner) if d.checkpoint else None,
        "control": dataclasses.asdict(d.cfg.control),
        "versions": versions(),
    }


def _drivers(d: Running) -> dict:
    if d.devices is None:
        return {}
    off = {"state": "off", "error": None}  # a camera left out: a model that needs no image, or no pyrealsense2
    return {
        name: {"state": driver.state.value, "error": driver.error} if driver is not None else off
        for name, driver in (("bus", d.devices.bus), ("camera", d.devices.camera), ("mic", d.devices.mic))
    }


def _latch(d: Running) -> dict:
    """Where the e-stop is kept, and whether the file says what the daemon holds (error: why not)."""
    latch = d.safety.latch
    return {"file": str(latch.path) if latch.path else None, "ok": not latch.error, "error": latch.error or None}


def _servos(d: Running) -> dict | None:
    """The servos' temperature, input voltage, hardware errors, limits and warnings; None before the bus is open."""
    if d.devices is None:
        return None
    return d.devices.bus.health.as_dict(full=True)


def _recording(d: Running) -> dict | None:
    """The recorder's state: None when not recording; ok false, with the error, once it stopped."""
    r = d.recorder
    if r is None:
        return None
    return {"ok": not r.failure, "path": str(r.writer.path), "steps": r.writer.n_steps, "error": r.failure or None}


def _last_tick(d: Running) -> dict | None:
    """The last tick's number and UNIX time (on the daemon's clock, the twin's injected offset in); None before."""
    last = d.task.last if d.task is not None else None
    if last is None:
        return None
    return {"tick": last.tick, "time": last.time + d.clocks.wall.injected, "mode": last.mode}


def health(d: Running) -> dict:
    """The part that changes: mode, schedule, counters, the drivers' states and the clocks.

    Cheap by design (a status flood must not slow the control): counts, no lists, no I/O.
    """
    counters = dataclasses.asdict(d.task.counters) if d.task is not None else {}
    return {
        "mode": d.mode,
        "reason": d.reason,
        "pattern": d.pattern.name,
        "estop": d.safety.estopped,
        "estop_latch": _latch(d),
        "recording": _recording(d),
        "pending_targets": d.timeline.count_pending(time.monotonic()),
        "uptime": time.monotonic() - d.started,
        "counters": {
            **counters,
            "watchdog_expiries": getattr(d.task.robot, "watchdog_expiries", 0) if d.task else 0,
            "restarts": d.supervisor.restarts if d.supervisor else 0,
            "failed_restarts": d.supervisor.failed_restarts if d.supervisor else 0,
            "torque_losses": d.devices.bus.torque_losses if d.devices else 0,  # armed servos found with torque off
            "commands_rejected": d.bridge.rejected if d.bridge else 0,
            "commands_dropped": d.bridge.dropped if d.bridge else 0,
            "estop_malformed": d.bridge.estop_malformed if d.bridge else 0,
            "estop_superseded": d.bridge.intake.superseded if d.bridge else 0,
            "commands_clamped": d.safety.clamped,
            "commands_braked": d.safety.braked,
            "view_frames_published": d.view.published if d.view else 0,
            "view_frames_dropped": d.view.dropped if d.view else 0,
        },
        "drivers": _drivers(d),
        "servos": _servos(d),
        "last_tick": _last_tick(d),
        "scheduling": getattr(d, "scheduling", None),  # dtxd.daemon.realtime: None until the control thread runs
        "clock": d.clocks.status(),
    }
