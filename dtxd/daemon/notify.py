"""systemd's notify protocol (sd_notify) without libsystemd: READY, WATCHDOG, STATUS, STOPPING."""

from __future__ import annotations

import os
import socket


def sd_notify(message: str) -> bool:
    """Send `message` to $NOTIFY_SOCKET; False when not run by systemd (or a test) that listens."""
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    address = "\0" + path[1:] if path.startswith("@") else path  # "@" marks an abstract socket
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.setblocking(False)  # a listener that stops reading must never stall the control loop
            s.connect(address)
            s.send(message.encode())
    except OSError:  # BlockingIOError included: the message is dropped, as systemd would not care
        return False
    return True
