"""What the daemon publishes each tick: the state, control and hit messages."""

from __future__ import annotations

from dtxd.control.task import TickRecord
from dtxd.daemon.bridge import Bridge
from dtxd.wire import tick_documents


def publish_tick(bridge: Bridge, rec: TickRecord) -> None:
    """One tick on `state` and `control`, and on `event/hit` if it struck."""
    for key, doc in tick_documents(rec.as_dict()).items():
        bridge.publish(key, doc)
