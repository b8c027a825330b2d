"""A NOTIFY_SOCKET that the tests listen on, as systemd does."""

from __future__ import annotations

import os
import socket
import tempfile
import threading
import time

from tests.support.loopback import wait_for


class Notifications:
    """A listening NOTIFY_SOCKET, drained by a thread as systemd drains it."""

    def __init__(self) -> None:
        self.path = os.path.join(tempfile.mkdtemp(prefix="dtxd-"), "notify")  # unix paths stay short
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.got: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            self.got += [(time.monotonic(), m) for m in data.split("\n") if m]

    def wait_for(self, message: str, timeout: float) -> bool:
        """Until `message` has come (True), or `timeout` s pass (False)."""
        return wait_for(lambda: any(m == message for _, m in self.got), timeout)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()
