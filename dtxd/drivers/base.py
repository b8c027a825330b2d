"""The driver contract: a ros2_control-style lifecycle, typed errors and timestamped samples.

Every driver (servo bus, camera, microphone) moves through the same states:

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE --deactivate--> INACTIVE
    any failure ----------------------------------------------> ERROR (with a reason)
    close() from any state --> FINALIZED (it always tries to leave the device safe)

Subclasses implement the `_on_*` hooks; the base class checks the transitions, records the
error reason and makes `close()` best-effort. Samples are delivered from the driver's own
thread to listeners, which must hand them on without blocking (the state cache takes a lock).
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


class State(enum.Enum):
    """Lifecycle state of a driver."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    FINALIZED = "finalized"


class DriverError(Exception):
    """A driver failure; the message names the device (port, serial number, servo ID)."""


class DeviceNotFound(DriverError):
    """The device is absent: no such port, serial number, audio device or servo ID."""


class CommError(DriverError):
    """The transport failed after its retries: timeouts, corrupt or short packets."""


class PortError(CommError):
    """The port itself failed: the OS or the serial library raised (an unplugged USB adapter, a
    second program reading the port). Not retried: the driver goes to ERROR and is reopened."""


class HardwareFault(DriverError):
    """The device reports a fault of its own (e.g. a servo's Hardware Error Status)."""


class LifecycleError(DriverError):
    """A call that the current lifecycle state does not allow."""


@dataclass(frozen=True)
class Sample(Generic[T]):
    """One reading: host monotonic time at receipt, the device's own clock, and the value."""

    host_time: float  # s, time.monotonic() when the driver received it
    device_time: float  # s, the device's clock (servo tick, frame timestamp, ADC time)
    seq: int  # per-driver counter, from 0
    value: T


Listener = Callable[[Sample], None]


class Driver(ABC):
    """Base class of all drivers: lifecycle, error state and sample listeners."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._state = State.UNCONFIGURED
        self._error: str | None = None
        self._listeners: list[Listener] = []
        self._seq = 0
        self._lock = threading.Lock()

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self._state

    @property
    def error(self) -> str | None:
        """Why the driver is in ERROR, or None."""
        return self._error

    def configure(self) -> None:
        """Open the transport and check the device (UNCONFIGURED or ERROR -> INACTIVE)."""
        if self._state is State.ERROR:
            self._safe_close()
        self._transition({State.UNCONFIGURED, State.ERROR}, self._on_configure, State.INACTIVE)

    def activate(self) -> None:
        """Start streaming or enable torque (INACTIVE -> ACTIVE)."""
        self._transition({State.INACTIVE}, self._on_activate, State.ACTIVE)

    def deactivate(self) -> None:
        """Stop streaming or disable torque (ACTIVE -> INACTIVE)."""
        self._transition({State.ACTIVE}, self._on_deactivate, State.INACTIVE)

    def close(self) -> None:
        """Leave the device safe and release it, whatever the state; never raises."""
        if self._state is State.FINALIZED:
            return
        if self._state is State.ACTIVE:
            try:
                self._on_deactivate()
            except Exception as exc:
                log.warning("%s: deactivate during close failed: %s", self.name, exc)
        self._safe_close()
        self._state = State.FINALIZED

    def fail(self, reason: str) -> None:
        """Enter ERROR with `reason` (called by the driver's own threads on a fault)."""
        log.error("%s: %s", self.name, reason)
        self._error = reason
        self._state = State.ERROR

    def __enter__(self) -> Driver:
        self.configure()
        self.activate()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _transition(self, allowed: set[State], hook: Callable[[], None], target: State) -> None:
        if self._state not in allowed:
            names = " or ".join(sorted(s.value for s in allowed))
            raise LifecycleError(f"{self.name}: cannot go to {target.value} from {self._state.value}, needs {names}")
        try:
            hook()
        except Exception as exc:
            self.fail(str(exc))
            raise
        self._error = None
        self._state = target

    def _safe_close(self) -> None:
        try:
            self._on_close()
        except Exception as exc:
            log.warning("%s: close failed: %s", self.name, exc)

    @abstractmethod
    def _on_configure(self) -> None: ...

    @abstractmethod
    def _on_activate(self) -> None: ...

    @abstractmethod
    def _on_deactivate(self) -> None: ...

    @abstractmethod
    def _on_close(self) -> None:
        """Release everything; called once per configure, also after errors. Must be idempotent."""

    # -- samples ---------------------------------------------------------------------------
    def add_listener(self, listener: Listener) -> None:
        """Call `listener(sample)` for every sample, from the driver's thread."""
        self._listeners.append(listener)

    def _emit(self, device_time: float, value: object, host_time: float | None = None) -> Sample:
        """Stamp a reading and hand it to the listeners; returns the sample."""
        with self._lock:
            seq = self._seq
            self._seq += 1
        sample = Sample(time.monotonic() if host_time is None else host_time, device_time, seq, value)
        for listener in self._listeners:
            listener(sample)
        return sample
