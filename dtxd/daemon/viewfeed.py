"""What the daemon publishes for `dtxd view`: the camera as JPEG, DTXNET's silhouette and flow.

The control thread only hands the tick's arrays to a one-slot mailbox and goes on; a thread of
its own encodes and publishes them. If that thread is still busy with the frame before, the new
one replaces the waiting one (counted in `dropped`): the loop never waits on a viewer. A rate
cap (`[view] rate`, a token bucket, so 10 Hz of 15 Hz ticks is 10 Hz) and a width cap on the
JPEG bound what a remote link carries, and while no one subscribes nothing is handed over at all
(Zenoh's matching listener keeps the bridge's answer to `subscribed` current).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Protocol

from dtxd.config import ViewConfig
from dtxd.wire import camera_jpeg, dtxnet_doc

if TYPE_CHECKING:  # only types: the view feed runs without the control core
    from dtxd.control.robot import Observation
    from dtxd.control.task import TickRecord

log = logging.getLogger(__name__)
CAMERA, DTXNET = "view/camera", "view/dtxnet"


class Publisher(Protocol):
    """The part of the Zenoh bridge the feed uses."""

    def publish(self, name: str, doc: dict) -> None: ...

    def publish_bytes(self, name: str, payload: bytes, attachment: bytes) -> None: ...

    def subscribed(self, name: str) -> bool: ...


class ViewFeed:
    """A tick listener that publishes the view's frames from a thread of its own; a context manager."""

    def __init__(self, bridge: Publisher, cfg: ViewConfig) -> None:
        self.bridge, self.cfg = bridge, cfg
        self.published = self.dropped = 0
        self._slot: tuple | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._credit, self._last = 1.0, time.monotonic()
        self._thread = threading.Thread(target=self._serve, name="view-feed", daemon=True)

    def __enter__(self) -> ViewFeed:
        if self.cfg.rate > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def __call__(self, rec: TickRecord, obs: Observation | None) -> None:
        """In the control thread: offer this tick's arrays, or drop them; never blocks."""
        if self.cfg.rate <= 0 or obs is None or (obs.image is None and obs.mask is None):
            return
        if not (self.bridge.subscribed(CAMERA) or self.bridge.subscribed(DTXNET)):
            return  # no viewer: nothing to hand over, no thread woken
        now = time.monotonic()
        # A token bucket that holds two: ticks a little early or late still get their frame at the cap.
        self._credit = min(2.0, self._credit + (now - self._last) * self.cfg.rate)
        self._last = now
        if self._credit < 1.0:
            return
        self._credit -= 1.0
        if not self._lock.acquire(blocking=False):  # the feed thread is taking the slot this instant
            self.dropped += 1
            return
        try:
            if self._slot is not None:
                self.dropped += 1  # the one before was never taken: the newest wins
            self._slot = (rec.tick, rec.time, obs.t - obs.frame_time, obs.image, obs.mask, obs.flow)
        finally:
            self._lock.release()
        self._wake.set()

    def _take(self) -> tuple | None:
        with self._lock:
            slot, self._slot = self._slot, None
            return slot

    def _serve(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            slot = self._take()
            if slot is None or self._stop.is_set():
                continue
            try:
                self._publish(*slot)
            except Exception:  # a frame that cannot be sent is not worth stopping the view for
                log.exception("view feed: frame of tick %d not published", slot[0])

    def _publish(self, tick: int, when: float, age: float, image, mask, flow) -> None:
        sent = False
        if image is not None and self.bridge.subscribed(CAMERA):
            meta = {"v": 1, "tick": tick, "time": when, "frame_age_ms": 1e3 * age if math.isfinite(age) else None}
            jpeg = camera_jpeg(image, self.cfg.width, self.cfg.quality)
            self.bridge.publish_bytes(CAMERA, jpeg, json.dumps(meta).encode())
            sent = True
        if self.cfg.dtxnet and mask is not None and flow is not None and self.bridge.subscribed(DTXNET):
            self.bridge.publish(DTXNET, dtxnet_doc(tick, when, mask, flow))
            sent = True
        self.published += sent
